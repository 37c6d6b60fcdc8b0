"""One video's group in a depthsync store: typed reads and writes with completion records.

See ``depthsync_storage.layout`` for the names and the completion-record protocol. Only this
module and ``depthsync_storage.store`` touch ``zarr`` (``chunk_files`` reads a local array's chunk files for
the checksum pass).
"""
from __future__ import annotations

import itertools
import math
import os
import zlib
from typing import Any, Iterable, Mapping

import numpy as np
import zarr
from zarr.codecs import ZstdCodec

from depthsync_storage import chunk_files as _chunk_files
from depthsync_storage import flush as _flush
from depthsync_storage import layout
from depthsync_storage import lease as _lease
from depthsync_storage import snapshot as _snapshot
from depthsync_storage.base import (
    StoreError,
    is_local,
    json_safe,
    oserror_text,
    store_errors,
    utc_now,
    writer_token,
)

#: the compressor of every array
COMPRESSORS = (ZstdCodec(level=3),)

#: how many of a node's verification problems a message lists
_PROBLEMS_SHOWN = 3


def _grid(shape: tuple[int, ...], chunks: tuple[int, ...]) -> tuple[int, ...]:
    """The number of chunks along each axis."""
    return tuple(math.ceil(int(n) / int(c)) if int(n) else 0 for n, c in zip(shape, chunks))


def _chunk_region(index: tuple[int, ...], shape: tuple[int, ...], chunks: tuple[int, ...]) -> tuple[slice, ...]:
    return tuple(slice(i * c, min((i + 1) * c, n)) for i, c, n in zip(index, chunks, shape))


def _crc(data: np.ndarray) -> str:
    """The CRC-32 of an array's values (C order, native bytes) as 8 hex digits."""
    flat = np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    return f"{zlib.crc32(flat) & 0xFFFFFFFF:08x}"


#: the most bytes the checksum pass reads from the store in one call (whole rows of chunks along the first axis)
SLAB_BYTES = 64 << 20


def _slab_rows(shape: tuple[int, ...], chunks: tuple[int, ...], dtype: Any) -> int:
    """How many rows of chunks (along axis 0) one read of the checksum pass takes: at least one."""
    row = int(chunks[0]) * math.prod(int(n) for n in shape[1:]) * np.dtype(dtype).itemsize
    return max(1, SLAB_BYTES // max(row, 1))


def _read_slab(arr: Any, first: int, rows: int, files: Any = None) -> tuple[int, Any]:
    """``(first, values)`` of ``rows`` rows of chunks from row ``first`` on, read in one call (zarr fetches the
    chunks together; ``files``, a ``chunk_files.plan`` of a local array, reads its chunk files directly), or
    ``(first, None)`` when that read fails (a damaged chunk: the pass then reads each chunk of the slab alone
    and names the one that fails)."""
    step = int(arr.chunks[0])
    try:
        if files is not None:
            return first, _chunk_files.read_rows(files, first, rows)
        return first, np.asarray(arr[first * step:min((first + rows) * step, int(arr.shape[0]))])
    except Exception:
        return first, None


def _dtype_name(dtype: Any) -> str:
    return np.dtype(dtype).name


def _region(key: Any, shape: tuple[int, ...]) -> tuple[list[tuple[int, int]], list[int]] | None:
    """The box ``arr[key]`` writes, as ``[(start, stop)]`` per axis and the axes an integer indexes; None
    for any other key (steps, arrays, masks: the chunks it touches are read back at finish)."""
    key = key if isinstance(key, tuple) else (key,)
    if sum(k is Ellipsis for k in key) > 1:
        return None
    if any(k is Ellipsis for k in key):
        i = next(j for j, k in enumerate(key) if k is Ellipsis)
        key = key[:i] + (slice(None),) * (len(shape) - len(key) + 1) + key[i + 1:]
    if len(key) > len(shape):
        return None
    key = key + (slice(None),) * (len(shape) - len(key))
    bounds, int_axes = [], []
    for axis, (k, n) in enumerate(zip(key, shape)):
        if isinstance(k, (int, np.integer)) and not isinstance(k, (bool, np.bool_)):
            k = int(k) + (int(n) if int(k) < 0 else 0)
            if not 0 <= k < n:
                return None
            bounds.append((k, k + 1))
            int_axes.append(axis)
        elif isinstance(k, slice):
            a, b, step = k.indices(int(n))
            if step != 1:
                return None
            bounds.append((a, max(a, b)))
        else:
            return None
    return bounds, int_axes

def _sums_of(data: np.ndarray, chunks: tuple[int, ...]) -> dict[int, str]:
    """The checksum of every chunk of ``data`` (an array as it is written, whole), by flat chunk index."""
    grid = _grid(data.shape, chunks)
    return {i: _crc(data[_chunk_region(idx, data.shape, chunks)])
            for i, idx in enumerate(itertools.product(*(range(g) for g in grid)))}


class WritableArray:
    """A pre-sized array handed to a writer that fills it in parts: ``arr[a:b] = data`` with store
    failures (``OSError``) raised as ``StoreError`` naming the store, the video and the array."""

    def __init__(self, video: "VideoGroup", path: str, array: zarr.Array, sums: dict[int, str] | None = None):
        self._video, self._path, self._array = video, path, array
        #: flat chunk index -> checksum of the chunks this writer wrote whole (the record's, at finish)
        self._sums = sums if sums is not None else {}

    def __setitem__(self, key: Any, value: Any) -> None:
        self._video.check_lease(f"writing {self._path!r}")
        try:
            self._array[key] = value
        except OSError as exc:
            raise self._video.error(f"cannot write array {self._path!r}: {oserror_text(exc)}") from exc
        self._track(key, value)

    def _track(self, key: Any, value: Any) -> None:
        """Checksum the chunks ``arr[key] = value`` wrote whole, from ``value`` as the array's dtype casts it;
        a chunk written in part is dropped (finish reads it back)."""
        shape, chunks = tuple(self._array.shape), tuple(self._array.chunks)
        box = _region(key, shape)
        if box is None:
            self._sums.clear()
            return
        bounds, int_axes = box
        size = [b - a for a, b in bounds]
        try:
            kept = [n for axis, n in enumerate(size) if axis not in int_axes]
            data = np.broadcast_to(np.asarray(value, dtype=self._array.dtype), kept).reshape(size)
        except (ValueError, TypeError):
            self._sums.clear()
            return
        grid = _grid(shape, chunks)
        spans = [range(a // c, math.ceil(b / c)) for (a, b), c in zip(bounds, chunks)]
        for idx in itertools.product(*spans):
            region = _chunk_region(idx, shape, chunks)
            flat = int(np.ravel_multi_index(idx, grid))
            if all(r.start >= a and r.stop <= b for r, (a, b) in zip(region, bounds)):
                inner = tuple(slice(r.start - a, r.stop - a) for r, (a, _) in zip(region, bounds))
                self._sums[flat] = _crc(data[inner])
            else:
                self._sums.pop(flat, None)

    def __getitem__(self, key: Any) -> Any:
        try:
            return self._array[key]
        except OSError as exc:
            raise self._video.error(f"cannot read array {self._path!r}: {oserror_text(exc)}") from exc

    def __getattr__(self, name: str) -> Any:
        return getattr(self._array, name)



class VideoGroup:
    """The group of one video: typed reads and writes with completion records.

    A completion record holds ``complete: true``, the ``cache_key``, the ``writer`` (host, pid, a
    fresh id) and what the data is: an array's ``shape``; a group's ``arrays`` (name -> shape;
    every array also carries the same ``writer``); optionally ``requires`` (path -> cache key of
    other results that belong to this one); ``checksums``: for each array (``"."``: the node
    itself) its shape, dtype, number of chunks and a CRC-32 per chunk of the values written, computed
    from the data as it was written (chunks written in part: read back at finish); under a lease,
    ``fence``: the lease's fencing token. :meth:`record` checks all of it against the store's
    metadata (no chunk is read) and answers None when anything is missing or different;
    :meth:`verify` reads the chunks back against the checksums (the tasks' cache check and
    ``depthsync status --verify`` call it), so a record never stands for data that is not there.
    A record without ``checksums`` (written before them) is trusted as before.
    """

    def __init__(self, group: zarr.Group, store_url: str, video_id: str):
        self.group = group
        self.store_url = store_url
        self.video_id = video_id
        self._tokens: dict[str, str] = {}  # path -> writer token of the arrays this object pre-sized
        self._sums: dict[str, dict[int, str]] = {}  # path -> checksums of the chunks written so far (create_array)

    def error(self, what: str) -> StoreError:
        """A ``StoreError`` whose one line names the store and the video, then ``what``."""
        return StoreError(f"store {self.store_url!r}, video {self.video_id!r}: {' '.join(what.split())}")

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.group.attrs)

    # ------------------------------------------------------------------ records
    def node(self, path: str) -> zarr.Array | zarr.Group | None:
        """The array or group at ``path`` (relative to the video), or None when absent/unreadable."""
        return _snapshot.remembered(("node", self.store_url, self.video_id, path), lambda: self._fresh_node(path))

    def _fresh_node(self, path: str) -> zarr.Array | zarr.Group | None:
        """:meth:`node` read from the store, also within a read snapshot."""
        try:
            return self.group[path]
        except Exception:  # absent, or metadata half-written by a killed writer
            return None

    def record(self, path: str) -> dict[str, Any] | None:
        """The attributes of ``path`` when it carries a completion record that the store's
        metadata bears out (see the class), else None."""
        return _snapshot.remembered(("record", self.store_url, self.video_id, path), lambda: self._record(path),
                                    copied=True)

    def _record(self, path: str) -> dict[str, Any] | None:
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
        sums = rec.get("checksums")
        if isinstance(sums, dict):  # shape, dtype and chunk count of each array, from its metadata
            for name, entry in sums.items():
                where = path if name == "." else f"{path}/{name}"
                if self._metadata_problem(where, node if name == "." else self.node(where), entry):
                    return False
        for other, other_key in (rec.get("requires") or {}).items():
            if not self.is_complete(other, other_key):
                return False
        return True

    def is_complete(self, path: str, cache_key: str) -> bool:
        """Whether ``path`` holds complete data written under ``cache_key``."""
        rec = self.record(path)
        return rec is not None and rec.get("cache_key") == cache_key

    # ------------------------------------------------------------------ verification
    def _checksums(self, arr: zarr.Array, known: dict[int, str] | None = None) -> dict[str, Any]:
        """What a record says of ``arr`` for a reader to verify: shape, dtype, the number of chunks and the
        checksum of each chunk's values (``known``: by flat chunk index, from the data as it was written;
        any other chunk is read back from the store)."""
        shape, chunks = tuple(arr.shape), tuple(arr.chunks)
        known = known or {}
        sums = [known[i] if i in known else _crc(np.asarray(arr[_chunk_region(idx, shape, chunks)]))
                for i, idx in enumerate(itertools.product(*(range(g) for g in _grid(shape, chunks))))]
        return {"shape": [int(n) for n in shape], "dtype": _dtype_name(arr.dtype), "chunks": len(sums),
                "crc32": sums}

    @staticmethod
    def _metadata_problem(where: str, arr: Any, entry: Any) -> str | None:
        """What the store's metadata contradicts in a record's checksum ``entry`` for ``where`` (None: nothing)."""
        if not isinstance(arr, zarr.Array):
            return f"{where}: no array"
        if not isinstance(entry, dict):
            return f"{where}: the record's checksums are unreadable"
        if [int(n) for n in entry.get("shape", [])] != [int(n) for n in arr.shape]:
            return f"{where}: shape {list(arr.shape)}, the record says {entry.get('shape')}"
        if entry.get("dtype") != _dtype_name(arr.dtype):
            return f"{where}: dtype {_dtype_name(arr.dtype)}, the record says {entry.get('dtype')}"
        grid = _grid(tuple(arr.shape), tuple(arr.chunks))
        if entry.get("chunks") != math.prod(grid) or len(entry.get("crc32") or []) != math.prod(grid):
            return f"{where}: {math.prod(grid)} chunks, the record says {entry.get('chunks')}"
        return None

    def _array_problems(self, where: str, arr: Any, entry: Any) -> list[str]:
        problem = self._metadata_problem(where, arr, entry)
        if problem is not None:
            return [problem]
        shape, chunks = tuple(arr.shape), tuple(arr.chunks)
        grid = _grid(shape, chunks)
        out = []
        slab: tuple[int, np.ndarray | None] = (-1, None)  # (first row of chunks, its values) read in one call
        rows = _slab_rows(shape, chunks, arr.dtype) if shape else 0
        files = _chunk_files.plan(arr) if shape else None  # a local array's chunk files, read without zarr
        for i, idx in enumerate(itertools.product(*(range(g) for g in grid))):
            at = f"{where}: chunk {i} ({'/'.join(map(str, idx)) or '0'})"
            region = _chunk_region(idx, shape, chunks)
            if shape and (slab[0] < 0 or not slab[0] <= idx[0] < slab[0] + rows):
                slab = _read_slab(arr, idx[0], rows, files)
            try:
                if slab[1] is not None:  # the chunk's values out of its slab: one read of the store per slab
                    off = slab[0] * chunks[0]
                    values = slab[1][(slice(region[0].start - off, region[0].stop - off), *region[1:])]
                else:  # no slab (a 0-d array, or a slab that did not read whole): the chunk alone
                    values = np.asarray(arr[region])
                found = _crc(values)
            except Exception as exc:  # a damaged chunk: zstd or zarr cannot decode it
                out.append(f"{at} is unreadable ({type(exc).__name__}: {' '.join(str(exc).split())[:200]})")
                continue
            if found != entry["crc32"][i]:
                out.append(f"{at} does not match its checksum (missing, damaged or rewritten)")
        return out

    def verify(self, path: str) -> list[str] | None:
        """Check the data of ``path`` against its record's checksums, reading every chunk once: ``[]`` when
        it bears them out, the problems found when not (one line each: the array and the chunk; also when
        there is no complete record), None for a record written before records carried checksums (trusted,
        as before)."""
        path = path.strip("/")
        return _snapshot.remembered(("verify", self.store_url, self.video_id, path), lambda: self._verify(path),
                                    copied=True)

    def _verify(self, path: str) -> list[str] | None:
        rec = self.record(path)
        if rec is None:
            return [f"{path}: no complete record"]
        sums = rec.get("checksums")
        if not isinstance(sums, dict):
            return None
        node = self.node(path)
        problems: list[str] = []
        for name, entry in sums.items():
            where = path if name == "." else f"{path}/{name}"
            try:
                problems.extend(self._array_problems(where, node if name == "." else self.node(where), entry))
            except OSError as exc:
                problems.append(f"{where}: cannot read: {oserror_text(exc)}")
        return problems

    def children(self, path: str) -> list[str]:
        """Names of the members of the group at ``path`` (empty when absent)."""
        node = self.node(path)
        if not isinstance(node, zarr.Group):
            return []
        return sorted(name for name, _ in node.members())

    # ------------------------------------------------------------------ writing
    def check_lease(self, doing: str) -> None:
        """Raise :class:`~depthsync_storage.base.LeaseLost` when this process writes the video under a lease
        (S3) that it has lost or may have lost (``ObjectLease.check``); a no-op without one."""
        _snapshot.forget()  # every write checks its lease first: what a read snapshot remembers may change
        lk = _lease.held(self.store_url, self.video_id)
        if lk is not None:
            lk.check(f"{doing} in video {self.video_id!r}")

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
        ``StoreError``: another writer replaced it meanwhile (possible only without a lock or lease)."""
        fresh = self._fresh_node(path)
        found = None if fresh is None else fresh.attrs.get("writer")
        if found != token:
            raise self.error(
                f"{path!r} was replaced by another writer ({found or 'none'}) while {token} wrote it; two runs of "
                "one video wrote at once (this store has no lock or lease: run one process per video)")

    def _finish(self, node: zarr.Array | zarr.Group, cache_key: str, fields: dict[str, Any]) -> None:
        """Set the completion record of ``node``, written last: one atomic rewrite of its zarr.json.

        Under a lease only while it is still this holder's (confirmed with the service), carrying its
        fencing token. The record is set on the node as the store holds it now, not on this writer's
        handle (whose metadata would overwrite another writer's), and only while that node still carries
        this writer's token (the handle's) and the shapes, dtypes and chunk counts its checksums were
        computed on."""
        path = node.path[len(self.group.path):].strip("/") if self.group.path else node.path.strip("/")
        token = node.attrs.get("writer")
        lk = _lease.held(self.store_url, self.video_id)
        if lk is not None:
            lk.confirm(f"setting the completion record of {path!r}")
            fields = {**fields, "fence": lk.fence}
        fresh = self._fresh_node(path)
        if fresh is None or isinstance(fresh, zarr.Array) != isinstance(node, zarr.Array):
            raise self.error(f"{path!r} was removed or replaced by another writer while this one wrote it")
        if token is not None:
            self._same_writer(path, token)
        for name, entry in (fields.get("checksums") or {}).items():
            where = path if name == "." else f"{path}/{name}"
            arr = fresh if name == "." else self._fresh_node(where)
            problem = self._metadata_problem(where, arr, entry)
            if problem is None and token is not None and name != "." and arr.attrs.get("writer") != token:
                problem = f"{where}: written by {arr.attrs.get('writer') or 'none'}, not by {token}"
            if problem is not None:
                raise self.error(f"{path!r} was replaced by another writer while this one wrote it ({problem}); two "
                                 "runs of one video wrote at once (this store has no lock or lease: run one process "
                                 "per video)")
        # durability on a local folder: the data reaches the disk before the record, the record before the
        # folders that name it (a power loss leaves no record without its data); fsspec stores: the service's
        folder = os.path.join(self.store_url, self.video_id, *path.split("/")) if is_local(self.store_url) else None
        record_file = os.path.join(folder, "zarr.json") if folder is not None else ""
        if folder is not None:
            _flush.flush_node(folder, skip=record_file)
        fresh.attrs.update(json_safe({**fields, "complete": True, "cache_key": cache_key, "completed_at": utc_now()}))
        if folder is not None:
            _flush.fsync(record_file)
            root, here = os.path.normpath(self.store_url), folder
            while len(here) >= len(root):
                _flush.fsync(here)
                here = os.path.dirname(here)

    @store_errors("write array")
    def write_array(self, path: str, data: np.ndarray, *, cache_key: str, attrs: dict[str, Any] | None = None,
                    requires: Iterable[str] | Mapping[str, str] = ()) -> None:
        """Write one array (replacing whatever was there) and then its completion record
        (``requires`` as in :meth:`finish`)."""
        self.check_lease(f"writing {path!r}")
        parent, name = self._parent(path)
        data = np.asarray(data)
        token = writer_token()
        a = dict(attrs or {})
        a.update({"complete": False, "cache_key": cache_key, "writer": token})
        arr = self._create_array(parent, name, data, a)
        self._same_writer(path, token)
        sums = {".": self._checksums(arr, _sums_of(np.ascontiguousarray(data), tuple(arr.chunks)))}
        self._finish(arr, cache_key, {"shape": list(data.shape), "checksums": sums,
                                      **self._requires(path, cache_key, requires)})

    @store_errors("write group")
    def write_group(
        self,
        path: str,
        arrays: dict[str, np.ndarray],
        *,
        cache_key: str,
        attrs: dict[str, Any] | None = None,
        array_attrs: dict[str, dict[str, Any]] | None = None,
        requires: Iterable[str] | Mapping[str, str] = (),
    ) -> None:
        """Write a group of arrays (replacing the group) and then the group's completion record,
        which names the arrays and their shapes (``requires`` as in :meth:`finish`).

        With ``arrays={}`` this writes a record only (metrics, an absent normal map).
        """
        self.check_lease(f"writing {path!r}")
        parent, name = self._parent(path)
        token = writer_token()
        a = dict(attrs or {})
        a.update({"complete": False, "cache_key": cache_key, "writer": token})
        g = parent.create_group(name, overwrite=True, attributes=json_safe(a))
        shapes, sums = {}, {}
        for arr_name, data in arrays.items():
            data = np.ascontiguousarray(data)
            extra = dict((array_attrs or {}).get(arr_name, {}))
            extra["writer"] = token
            arr = self._create_array(g, arr_name, data, extra)
            shapes[arr_name] = list(data.shape)
            sums[arr_name] = self._checksums(arr, _sums_of(data, tuple(arr.chunks)))
        self._same_writer(path, token)
        self._finish(g, cache_key, {"arrays": shapes, "checksums": sums, "writer": token,
                                    **self._requires(path, cache_key, requires)})

    @store_errors("create group")
    def create_group(self, path: str, *, cache_key: str, attrs: dict[str, Any] | None = None) -> None:
        """Start a group (replacing whatever was there) for a writer that fills its arrays in parts:
        :meth:`create_array` under ``path`` pre-sizes them, :meth:`finish` of ``path`` sets the
        group's record (naming the arrays, each carrying this writer's token) once all are written."""
        self.check_lease(f"creating {path!r}")
        parent, name = self._parent(path)
        token = writer_token()
        a = dict(attrs or {})
        a.update({"complete": False, "cache_key": cache_key, "writer": token})
        parent.create_group(name, overwrite=True, attributes=json_safe(a))
        self._tokens[path.strip("/")] = token

    @store_errors("create array")
    def create_array(
        self, path: str, shape: tuple[int, ...], dtype: Any, *, cache_key: str, attrs: dict[str, Any] | None = None
    ) -> WritableArray:
        """Pre-size an array (replacing whatever was there) for a writer that fills it in parts;
        call :meth:`finish` with the same ``cache_key`` once every part is written."""
        self.check_lease(f"creating {path!r}")
        parent, name = self._parent(path)
        group_path = path.strip("/").rpartition("/")[0]
        # an array of a group started by create_group carries the group's token (its record checks it)
        token = self._tokens.get(group_path) if group_path else None
        meta = dict(attrs or {})
        if token is not None:  # a member: the group's record speaks for it (as write_group's arrays)
            meta["writer"] = token
        else:
            meta.update({"complete": False, "cache_key": cache_key, "writer": writer_token()})
        arr = self._new_array(parent, name, tuple(shape), dtype, meta)
        if token is None:
            self._tokens[path] = meta["writer"]
        sums: dict[int, str] = {}
        self._sums[path.strip("/")] = sums
        return WritableArray(self, path, arr, sums)

    @store_errors("finish")
    def finish(
        self, path: str, cache_key: str, attrs: dict[str, Any] | None = None,
        requires: Iterable[str] | Mapping[str, str] = (),
    ) -> None:
        """Set the completion record of ``path`` (after all its data is written).

        ``requires``: other results this one belongs to or was made from: paths written by the same
        task under the same ``cache_key`` (e.g. the decode's ``intrinsics``), or a mapping path ->
        cache key (e.g. the decode a result was computed from); the record is then complete only
        while they are.
        """
        path = path.strip("/")
        self.check_lease(f"finishing {path!r}")
        node = self.node(path)
        if node is None:
            raise self.error(f"nothing at {path!r} to finish")
        token = self._tokens.pop(path, None)
        if token is not None:
            self._same_writer(path, token)
        fields: dict[str, Any] = dict(json_safe(attrs or {}))
        if isinstance(node, zarr.Array):
            fields["shape"] = list(node.shape)
            fields["checksums"] = {".": self._checksums(node, self._sums.pop(path, None))}
        else:
            members = [(n, m) for n, m in node.members() if isinstance(m, zarr.Array)]
            fields["arrays"] = {n: list(m.shape) for n, m in members}
            fields["checksums"] = {n: self._checksums(m, self._sums.pop(f"{path}/{n}", None)) for n, m in members}
            if token is not None:  # a group started by create_group: every array must be this writer's
                for n, m in members:
                    if m.attrs.get("writer") != token:
                        raise self.error(f"{path}/{n!r} was not written by this writer ({token}); "
                                         "pre-size a group's arrays with create_array after create_group")
                fields["writer"] = token
        fields.update(self._requires(path, cache_key, requires))
        self._finish(node, cache_key, fields)

    def _requires(self, path: str, cache_key: str, requires: Iterable[str] | Mapping[str, str]) -> dict[str, Any]:
        """The record's ``requires`` field, each named result checked complete now."""
        pairs = requires.items() if isinstance(requires, Mapping) else ((other, cache_key) for other in requires)
        need = {}
        for other, other_key in pairs:
            if not self.is_complete(other, other_key):
                raise self.error(f"{path!r} requires {other!r} under key {other_key}, which is not complete")
            need[other] = other_key
        return {"requires": need} if need else {}

    @store_errors("invalidate")
    def invalidate(self, path: str) -> None:
        """Drop the completion record of ``path`` (its data is overwritten by the next writer)."""
        self.check_lease(f"invalidating {path!r}")
        node = self.node(path)
        if node is not None:
            node.attrs.update({"complete": False})

    def delete(self, path: str) -> None:
        """Remove the node at ``path`` and everything under it. Every completion record in it is dropped
        first, so a delete stopped halfway (a kill, an object store's partial delete) leaves nodes that
        read as absent, never as complete."""
        self.check_lease(f"deleting {path!r}")
        node = self.node(path)
        if node is None:
            return
        stack = [(path, node)]
        while stack:
            p, n = stack.pop()
            if n.attrs.get("complete") is True:
                n.attrs.update({"complete": False})
            if isinstance(n, zarr.Group):
                stack.extend((f"{p}/{name}", child) for name, child in n.members())
        parent, name = self._parent(path)
        try:
            del parent[name]
        except KeyError:  # gone meanwhile
            pass

    # ------------------------------------------------------------------ reading
    @store_errors("read array")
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
