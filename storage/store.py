"""Reading and writing a depthsync store: a Zarr 3 hierarchy in a local folder or at any fsspec URL.

See ``depthsync_storage.layout`` for the names and the completion-record protocol. Only this
module touches ``zarr``; the flows call :class:`DepthStore` and :class:`VideoGroup`.
"""
from __future__ import annotations

import contextlib
import os
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from depthsync_storage import layout
from depthsync_storage import lock as _lock
from depthsync_storage.base import (  # noqa: F401  (re-exported: depthsync_storage.store.StoreError, ...)
    StoreError,
    VideoInUse,
    _now,
    _oserror_text,
    _store_errors,
    _writer_token,
    dumps,
    is_local,
    json_safe,
    normalise_url,
)

#: the compressor of every array
COMPRESSORS = (ZstdCodec(level=3),)



class DepthStore:
    """A store: one group per video under the root group.

    ``DepthStore.open("results.zarr")`` (a folder, created when absent) or
    ``DepthStore.open("s3://bucket/results.zarr")`` (any fsspec URL; ``memory://`` for tests).
    """

    def __init__(self, root: zarr.Group, url: str, read_only: bool = False):
        self.root = root
        self.url = url
        self.read_only = read_only

    @classmethod
    def open(cls, url: str | os.PathLike[str], mode: str = "a") -> "DepthStore":
        """Open (``mode="a"``, created when absent) or open read-only (``mode="r"``)."""
        norm = normalise_url(url)
        if mode == "r":
            if is_local(norm) and not os.path.isdir(norm):
                raise StoreError(f"store {os.fspath(url)!r}: no such folder; expected a depthsync Zarr store")
            try:
                root = zarr.open_group(store=norm, mode="r")
            except Exception as exc:  # not a zarr group
                raise StoreError(f"store {os.fspath(url)!r}: not a Zarr group ({exc})") from None
            if root.metadata.zarr_format != 3:
                raise StoreError(f"store {os.fspath(url)!r}: Zarr format {root.metadata.zarr_format}, expected 3")
            return cls(root, norm, read_only=True)
        if is_local(norm):
            parent = os.path.dirname(norm) or "."
            if not os.path.isdir(parent):
                raise StoreError(f"store {os.fspath(url)!r}: parent folder {parent!r} does not exist")
            if os.path.exists(norm) and not os.path.isdir(norm):
                raise StoreError(f"store {os.fspath(url)!r}: is a file; expected a folder (a Zarr store)")
        try:
            root = zarr.open_group(store=norm, mode="a", zarr_format=3)
        except Exception as exc:
            raise StoreError(f"store {os.fspath(url)!r}: cannot open as a Zarr 3 group ({exc})") from None
        if "layout_version" not in root.attrs:
            root.attrs.update({"depthsync_store": True, "layout_version": layout.LAYOUT_VERSION})
        return cls(root, norm)

    # ------------------------------------------------------------------ videos
    def video_ids(self) -> list[str]:
        """The ids of the video groups, sorted."""
        ids = []
        for name, node in self.root.members():
            if isinstance(node, zarr.Group) and "source" in node.attrs:
                ids.append(name)
        return sorted(ids)

    def has_video(self, video_id: str) -> bool:
        return video_id in self.video_ids()

    def video(self, video_id: str) -> "VideoGroup":
        try:
            node = self.root[video_id]
        except KeyError:
            raise StoreError(
                f"store {self.url!r} has no video {video_id!r}; it has {', '.join(self.video_ids()) or 'none'}"
            ) from None
        if not isinstance(node, zarr.Group):
            raise StoreError(f"store {self.url!r}: {video_id!r} is not a video group")
        return VideoGroup(node, self.url, video_id)

    def claim_video(self, name: str, source: str, kind: str = "", taken: Iterable[str] = ()) -> str:
        """The id of the video group for input ``source`` named ``name``, created when absent.

        The id is ``name`` sanitised; when a group of that id already belongs to another source (or
        the id is in ``taken``), a short hash of the source is appended. The same source always
        gets the same id back, which is what makes a rerun find its earlier results.

        One source maps to one group also when two processes claim it at once (local stores: the
        claim holds ``<store>.locks/claim.lock``; the group is created with its attributes in one
        write, never with ``overwrite``) and after a process died between creating a group and
        writing its attributes (a bare group, no ``source``, is reused, not shadowed).
        """
        base = layout.sanitise_name(name)
        taken = set(taken)
        candidates = [c for c in (base, layout.disambiguate(base, source)) if c not in taken]
        claim = self._lock("claim.lock", f"store {self.url!r} (claiming a video id)")
        try:
            ctx = claim.hold() if claim is not None and not self.read_only else contextlib.nullcontext()
            with ctx:
                return self._claim(name, source, kind, base, candidates)
        except _lock.LockError as exc:  # pragma: no cover - only with a timeout
            raise StoreError(str(exc)) from None
        except OSError as exc:
            raise StoreError(f"store {self.url!r}: cannot claim a video group for {source!r}: "
                             f"{_oserror_text(exc)}") from exc

    def _claim(self, name: str, source: str, kind: str, base: str, candidates: list[str]) -> str:
        groups = {c: self._group_or_none(c) for c in candidates}
        # the group that already belongs to this source wins (also over a bare group before it)
        for c, g in groups.items():
            if g is not None and g.attrs.get("source") == source:
                return c
        attrs = {"name": name, "source": source, "kind": kind, "layout_version": layout.LAYOUT_VERSION,
                 "created": _now()}
        for c in candidates:
            g = groups[c]
            if g is not None and "source" in g.attrs:
                continue  # another source's
            if self.read_only:
                raise StoreError(f"store {self.url!r} is read-only; cannot add video {c!r}")
            if g is None:
                try:  # group and attributes in one write of its zarr.json
                    self.root.create_group(c, attributes=json_safe(attrs))
                except zarr.errors.ContainsArrayError:  # an array of that name: not ours to replace
                    continue
                except zarr.errors.ContainsGroupError:  # created meanwhile (object stores: no claim lock)
                    g = self._group_or_none(c)
                    if g is not None and g.attrs.get("source") not in (None, source):
                        continue
                    if g is not None and g.attrs.get("source") == source:
                        return c
                    if g is None:
                        continue
                else:
                    return c
            # a bare group (a process died between creating it and writing its attributes): reuse it
            g.attrs.update(json_safe({**attrs, "reused_bare_group": True}))
            return c
        raise StoreError(f"store {self.url!r}: cannot find a free video id for {source!r} (tried {base!r})")

    # ------------------------------------------------------------------ locks
    def _lock(self, filename: str, what: str) -> "_lock.FileLock | None":
        if not is_local(self.url):
            return None
        return _lock.FileLock(os.path.join(_lock.lock_dir(self.url), filename), what)

    def video_lock(self, video_id: str) -> "_lock.FileLock | None":
        """The lock of ``video_id``'s writers (``<store>.locks/<video_id>.lock``); None for fsspec
        URLs (object stores have no lock: see the README, "Concurrent runs")."""
        return self._lock(f"{video_id}.lock", f"video {video_id!r} in store {self.url!r}")

    @contextlib.contextmanager
    def lock_video(
        self, video_id: str, timeout: float | None = None, on_wait: Callable[[str], None] | None = None
    ) -> Iterator[None]:
        """Hold the lock of ``video_id``'s writers for the ``with`` block (a no-op on object stores).

        Waits up to ``timeout`` seconds for another holder (None: no limit; 0: one try), calling
        ``on_wait("waiting for process N (since T) ...")`` once when it has to wait; past the
        timeout raises :class:`VideoInUse` ("video X is in use by process N since T").
        """
        lk = self.video_lock(video_id)
        if lk is None or self.read_only:
            yield
            return

        def waiting(holder: dict[str, Any] | None) -> None:
            if on_wait is not None:
                who = (f"process {holder.get('pid')} (host {holder.get('host')}, since {holder.get('started')})"
                       if holder else "another process")
                on_wait(f"video {video_id}: waiting for {who}, which is writing it (lock {lk.path}; "
                        f"{_lock.TIMEOUT_ENV} sets how long to wait)")

        try:
            lk.acquire(timeout, waiting)
        except _lock.LockError as exc:
            raise VideoInUse(str(exc)) from None
        except OSError as exc:
            raise StoreError(f"store {self.url!r}, video {video_id!r}: cannot lock {lk.path!r}: "
                             f"{_oserror_text(exc)}") from exc
        try:
            yield
        finally:
            lk.release()

    def video_in_use(self, video_id: str) -> bool:
        """Whether another process (or another lock of this one) holds ``video_id``'s lock now."""
        lk = self.video_lock(video_id)
        return lk is not None and lk.is_locked()

    def _group_or_none(self, name: str) -> zarr.Group | None:
        try:
            node = self.root[name]
        except KeyError:
            return None
        return node if isinstance(node, zarr.Group) else None



class _WritableArray:
    """A pre-sized array handed to a writer that fills it in parts: ``arr[a:b] = data`` with store
    failures (``OSError``) raised as ``StoreError`` naming the store, the video and the array."""

    def __init__(self, video: "VideoGroup", path: str, array: zarr.Array):
        self._video, self._path, self._array = video, path, array

    def __setitem__(self, key: Any, value: Any) -> None:
        try:
            self._array[key] = value
        except OSError as exc:
            raise self._video.error(f"cannot write array {self._path!r}: {_oserror_text(exc)}") from exc

    def __getitem__(self, key: Any) -> Any:
        try:
            return self._array[key]
        except OSError as exc:
            raise self._video.error(f"cannot read array {self._path!r}: {_oserror_text(exc)}") from exc

    def __getattr__(self, name: str) -> Any:
        return getattr(self._array, name)



class VideoGroup:
    """The group of one video: typed reads and writes with completion records.

    A completion record holds ``complete: true``, the ``cache_key``, the ``writer`` (host, pid, a
    fresh id) and what the data is: an array's ``shape``; a group's ``arrays`` (name -> shape;
    every array also carries the same ``writer``); optionally ``requires`` (path -> cache key of
    other results that belong to this one). :meth:`record` checks all of it against the store's
    metadata (no chunk is read) and answers None when anything is missing or different, so a
    record never stands for data that is not there.
    """

    def __init__(self, group: zarr.Group, store_url: str, video_id: str):
        self.group = group
        self.store_url = store_url
        self.video_id = video_id
        self._tokens: dict[str, str] = {}  # path -> writer token of the arrays this object pre-sized

    def error(self, what: str) -> StoreError:
        """A ``StoreError`` whose one line names the store and the video, then ``what``."""
        return StoreError(f"store {self.store_url!r}, video {self.video_id!r}: {' '.join(what.split())}")

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.group.attrs)

    # ------------------------------------------------------------------ records
    def node(self, path: str) -> zarr.Array | zarr.Group | None:
        """The array or group at ``path`` (relative to the video), or None when absent/unreadable."""
        try:
            return self.group[path]
        except Exception:  # absent, or metadata half-written by a killed writer
            return None

    def record(self, path: str) -> dict[str, Any] | None:
        """The attributes of ``path`` when it carries a completion record that the store's
        metadata bears out (see the class), else None."""
        node = self.node(path)
        if node is None:
            return None
        attrs = dict(node.attrs)
        if attrs.get("complete") is not True:
            return None
        return attrs if self._bears_out(path, node, attrs) else None

    def _bears_out(self, path: str, node: zarr.Array | zarr.Group, rec: dict[str, Any]) -> bool:
        if isinstance(node, zarr.Array):
            shape = rec.get("shape")
            if shape is not None and [int(x) for x in shape] != [int(x) for x in node.shape]:
                return False
        else:
            arrays = rec.get("arrays")
            if not isinstance(arrays, dict):  # a record from before records listed their arrays
                names = layout.legacy_arrays(path, rec)
                if names is None:
                    return False
                for name in names:
                    if not isinstance(self.node(f"{path}/{name}"), zarr.Array):
                        return False
                frames = (int(rec["end"]) - int(rec["start"])) if "start" in rec and "end" in rec else None
                if frames is not None:  # windows and tracks: every array spans the window's frames
                    for name in names:
                        child = self.node(f"{path}/{name}")
                        axis = layout.FRAME_AXIS.get(name, 0)
                        if axis is not None and int(child.shape[axis]) != frames:
                            return False
                arrays = {}
            writer = rec.get("writer")
            for name, shape in arrays.items():
                child = self.node(f"{path}/{name}")
                if not isinstance(child, zarr.Array):
                    return False
                if [int(x) for x in shape] != [int(x) for x in child.shape]:
                    return False
                if writer is not None and child.attrs.get("writer") != writer:
                    return False  # replaced by another writer since this record was set
        for other, other_key in (rec.get("requires") or {}).items():
            if not self.is_complete(other, other_key):
                return False
        return True

    def is_complete(self, path: str, cache_key: str) -> bool:
        """Whether ``path`` holds complete data written under ``cache_key``."""
        rec = self.record(path)
        return rec is not None and rec.get("cache_key") == cache_key

    def children(self, path: str) -> list[str]:
        """Names of the members of the group at ``path`` (empty when absent)."""
        node = self.node(path)
        if not isinstance(node, zarr.Group):
            return []
        return sorted(name for name, _ in node.members())

    # ------------------------------------------------------------------ writing
    def _parent(self, path: str) -> tuple[zarr.Group, str]:
        parts = path.strip("/").split("/")
        g = self.group
        for p in parts[:-1]:
            g = g.require_group(p)
        return g, parts[-1]

    def _new_array(self, parent: zarr.Group, name: str, shape: tuple[int, ...], dtype: Any,
                   attrs: dict[str, Any]) -> zarr.Array:
        dims = layout.DIMS.get(name)
        if dims is not None and len(dims) != len(shape):
            raise ValueError(f"array {name!r} must have {len(dims)} dimensions {dims}, got shape {tuple(shape)}")
        meta = {"units": layout.UNITS.get(name, "")}
        meta.update(attrs)
        return parent.create_array(
            name,
            shape=tuple(shape),
            chunks=layout.chunks_for(name, tuple(shape)),
            dtype=dtype,
            compressors=COMPRESSORS,
            dimension_names=dims,
            attributes=json_safe(meta),
            overwrite=True,  # only ever over an incomplete node: writers of one video hold its lock
        )

    def _create_array(self, parent: zarr.Group, name: str, data: np.ndarray, attrs: dict[str, Any]) -> zarr.Array:
        data = np.ascontiguousarray(data)
        arr = self._new_array(parent, name, data.shape, data.dtype, attrs)
        if data.size:
            arr[...] = data
        return arr

    def _same_writer(self, path: str, token: str) -> None:
        """The node at ``path`` still carries this writer's token (re-read from the store), or a
        ``StoreError``: another writer replaced it meanwhile (possible only without the lock)."""
        fresh = self.node(path)
        found = None if fresh is None else fresh.attrs.get("writer")
        if found != token:
            raise self.error(
                f"{path!r} was replaced by another writer ({found or 'none'}) while {token} wrote it; two runs of "
                "one video wrote at once (object stores have no lock: run one process per video)")

    def _finish(self, node: zarr.Array | zarr.Group, cache_key: str, fields: dict[str, Any]) -> None:
        # the completion record, written last: one atomic rewrite of the node's zarr.json
        node.attrs.update(json_safe({**fields, "complete": True, "cache_key": cache_key, "completed_at": _now()}))

    @_store_errors("write array")
    def write_array(self, path: str, data: np.ndarray, *, cache_key: str, attrs: dict[str, Any] | None = None) -> None:
        """Write one array (replacing whatever was there) and then its completion record."""
        parent, name = self._parent(path)
        data = np.asarray(data)
        token = _writer_token()
        a = dict(attrs or {})
        a.update({"complete": False, "cache_key": cache_key, "writer": token})
        arr = self._create_array(parent, name, data, a)
        self._same_writer(path, token)
        self._finish(arr, cache_key, {"shape": list(data.shape)})

    @_store_errors("write group")
    def write_group(
        self,
        path: str,
        arrays: dict[str, np.ndarray],
        *,
        cache_key: str,
        attrs: dict[str, Any] | None = None,
        array_attrs: dict[str, dict[str, Any]] | None = None,
    ) -> None:
        """Write a group of arrays (replacing the group) and then the group's completion record,
        which names the arrays and their shapes.

        With ``arrays={}`` this writes a record only (metrics, an absent normal map).
        """
        parent, name = self._parent(path)
        token = _writer_token()
        a = dict(attrs or {})
        a.update({"complete": False, "cache_key": cache_key, "writer": token})
        g = parent.create_group(name, overwrite=True, attributes=json_safe(a))
        shapes = {}
        for arr_name, data in arrays.items():
            data = np.asarray(data)
            extra = dict((array_attrs or {}).get(arr_name, {}))
            extra["writer"] = token
            self._create_array(g, arr_name, data, extra)
            shapes[arr_name] = list(data.shape)
        self._same_writer(path, token)
        self._finish(g, cache_key, {"arrays": shapes, "writer": token})

    @_store_errors("create array")
    def create_array(
        self, path: str, shape: tuple[int, ...], dtype: Any, *, cache_key: str, attrs: dict[str, Any] | None = None
    ) -> _WritableArray:
        """Pre-size an array (replacing whatever was there) for a writer that fills it in parts;
        call :meth:`finish` with the same ``cache_key`` once every part is written."""
        parent, name = self._parent(path)
        token = _writer_token()
        meta = dict(attrs or {})
        meta.update({"complete": False, "cache_key": cache_key, "writer": token})
        arr = self._new_array(parent, name, tuple(shape), dtype, meta)
        self._tokens[path] = token
        return _WritableArray(self, path, arr)

    @_store_errors("finish")
    def finish(
        self, path: str, cache_key: str, attrs: dict[str, Any] | None = None, requires: Iterable[str] = ()
    ) -> None:
        """Set the completion record of ``path`` (after all its data is written).

        ``requires``: paths of other results written by the same task under the same
        ``cache_key`` (e.g. the decode's ``intrinsics``); the record is then complete only while
        they are.
        """
        node = self.node(path)
        if node is None:
            raise self.error(f"nothing at {path!r} to finish")
        token = self._tokens.pop(path, None)
        if token is not None:
            self._same_writer(path, token)
        fields: dict[str, Any] = dict(json_safe(attrs or {}))
        if isinstance(node, zarr.Array):
            fields["shape"] = list(node.shape)
        else:
            fields["arrays"] = {n: list(m.shape) for n, m in node.members() if isinstance(m, zarr.Array)}
        need = {}
        for other in requires:
            if not self.is_complete(other, cache_key):
                raise self.error(f"{path!r} requires {other!r} under key {cache_key}, which is not complete")
            need[other] = cache_key
        if need:
            fields["requires"] = need
        self._finish(node, cache_key, fields)

    @_store_errors("invalidate")
    def invalidate(self, path: str) -> None:
        """Drop the completion record of ``path`` (its data is overwritten by the next writer)."""
        node = self.node(path)
        if node is not None:
            node.attrs.update({"complete": False})

    # ------------------------------------------------------------------ reading
    @_store_errors("read array")
    def read(self, path: str, frames: slice | None = None) -> np.ndarray:
        """The array at ``path`` (only ``frames`` along axis 0 when given); ``StoreError`` naming
        it when absent."""
        node = self.node(path)
        if not isinstance(node, zarr.Array):
            raise self.error(f"no array {path!r}")
        if node.size == 0:
            return np.zeros(node.shape, dtype=node.dtype)
        return node[frames] if frames is not None else node[...]

    def read_attrs(self, path: str) -> dict[str, Any]:
        node = self.node(path)
        if node is None:
            raise self.error(f"nothing at {path!r}")
        return dict(node.attrs)

    def shape(self, path: str) -> tuple[int, ...]:
        node = self.node(path)
        if not isinstance(node, zarr.Array):
            raise self.error(f"no array {path!r}")
        return tuple(node.shape)
