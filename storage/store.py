"""Reading and writing a depthsync store: a Zarr 3 hierarchy in a local folder or at any fsspec URL.

See ``depthsync_storage.layout`` for the names and the completion-record protocol. Only this
module and ``depthsync_storage.video`` (:class:`VideoGroup`) touch ``zarr``; the flows call
:class:`DepthStore` and :class:`VideoGroup`.
"""
from __future__ import annotations

import contextlib
import os
import sys
from typing import Any, Callable, Iterable, Iterator

import zarr

from depthsync_storage import layout
from depthsync_storage import lease as _lease
from depthsync_storage import lock as _lock
from depthsync_storage import snapshot as _snapshot
from depthsync_storage.redact import redact_url
from depthsync_storage.video import COMPRESSORS, VideoGroup, WritableArray  # noqa: F401  (re-exported)
from depthsync_storage.base import (  # noqa: F401  (re-exported: depthsync_storage.store.StoreError, ...)
    StoreError,
    VideoInUse,
    utc_now,
    oserror_text,
    store_errors,
    writer_token,
    dumps,
    is_local,
    json_safe,
    normalise_url,
)




def _store_lock(url: str, filename: str, what: str, probe: bool = True) -> "_lock.FileLock | _lease.ObjectLease | None":
    """The lock ``<store>.locks/<filename>``: a lock file for a local store, a lease object for an S3
    store whose service honours conditional writes (``depthsync_storage.lease``), else None (no
    exclusion: other fsspec URLs, ``DEPTHSYNC_OBJECT_LOCKS=0``, or a service that ignores the
    conditions, which is said once on stderr). ``probe=False`` (a read-only store: it only asks who
    holds a lease) skips the probe, which writes."""
    if is_local(url):
        return _lock.FileLock(os.path.join(_lock.lock_dir(url), filename), what)
    if not _lease.supports(url) or not _lease.leases_enabled():
        return None
    try:
        _lease.lease_seconds()
    except ValueError as exc:
        raise StoreError(f"store {url!r}: {exc}") from None
    if not probe:
        return _lease.ObjectLease(_lease.lock_url(url, filename), what)
    try:
        ok = _lease.conditional_writes(url)
    except FileNotFoundError as exc:
        raise StoreError(f"store {url!r}: {oserror_text(exc)}; expected an existing bucket") from None
    except OSError as exc:
        raise StoreError(f"store {url!r}: cannot write its lease objects under {_lease.lock_url(url, '')!r} "
                         f"({oserror_text(exc)}); {_lease.ENABLE_ENV}=0 runs without them (then do not run "
                         f"one video twice at once)") from None
    if not ok:
        if url not in _UNGUARDED:
            _UNGUARDED.add(url)
            print(f"depthsync: warning: store {redact_url(url)!r}: the S3 service ignores conditional writes "
                  f"(If-None-Match), so runs of one video are not excluded there; do not run one video twice "
                  f"at once", file=sys.stderr, flush=True)
        return None
    return _lease.ObjectLease(_lease.lock_url(url, filename), what)


_UNGUARDED: set[str] = set()


def _open_or_create(norm: str) -> zarr.Group:
    """The Zarr 3 root group at ``norm``, created when absent; a group created by another writer
    between zarr's existence check and its create is opened (``mode="a"`` raises there)."""
    try:
        return zarr.open_group(store=norm, mode="a", zarr_format=3)
    except Exception:
        try:
            return zarr.open_group(store=norm, mode="r+", zarr_format=3)
        except Exception:
            pass
        raise


def _existing_store(norm: str) -> zarr.Group | None:
    """The root group at ``norm`` when it is already a finished depthsync store (its attributes
    written), else None (absent, bare, or unreadable: the caller creates or reports it)."""
    if is_local(norm) and not os.path.isdir(norm):
        return None
    try:
        root = zarr.open_group(store=norm, mode="r+", zarr_format=3)
    except Exception:
        return None
    return root if "layout_version" in root.attrs else None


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
        # Two runs may create one store at once: locally they take turns on <store>.locks/claim.lock
        # (creating the root group and writing its attributes are two writes); elsewhere, a run
        # that finds the group made by another between zarr's check and its create opens it.
        existing = _snapshot.remembered(("store", norm), lambda: _existing_store(norm))  # read snapshots: once
        if existing is not None:  # the common case, every task's open: no lock needed (nor a lease's requests)
            return cls(existing, norm)
        creation = _store_lock(norm, "claim.lock", f"store {norm!r} (creating it)")
        ctx = creation.hold() if creation is not None else contextlib.nullcontext()
        try:
            with ctx:
                root = _open_or_create(norm)
                if "layout_version" not in root.attrs:
                    root.attrs.update({"depthsync_store": True, "layout_version": layout.LAYOUT_VERSION})
        except OSError as exc:
            raise StoreError(f"store {os.fspath(url)!r}: cannot open or create: {oserror_text(exc)}") from None
        except Exception as exc:
            raise StoreError(f"store {os.fspath(url)!r}: cannot open as a Zarr 3 group ({exc})") from None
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
            node = _snapshot.remembered(("video", self.url, video_id), lambda: self.root[video_id])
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

        One source maps to one group also when two processes claim it at once (the claim holds
        ``<store>.locks/claim.lock``, a lock file or on S3 a lease; the group is created with its attributes in one
        write, never with ``overwrite``) and after a process died between creating a group and
        writing its attributes (a bare group, no ``source``, is reused, not shadowed).
        """
        base = layout.sanitise_name(name)
        taken = set(taken)
        candidates = [c for c in (base, layout.disambiguate(base, source)) if c not in taken]
        claim = self._lock("claim.lock", f"store {redact_url(self.url)!r} (claiming a video id)")
        try:
            ctx = claim.hold() if claim is not None and not self.read_only else contextlib.nullcontext()
            with ctx:
                return self._claim(name, source, kind, base, candidates)
        except _lock.LockError as exc:  # pragma: no cover - only with a timeout
            raise StoreError(str(exc)) from None
        except OSError as exc:
            raise StoreError(f"store {self.url!r}: cannot claim a video group for {source!r}: "
                             f"{oserror_text(exc)}") from exc

    def _claim(self, name: str, source: str, kind: str, base: str, candidates: list[str]) -> str:
        groups = {c: self._group_or_none(c) for c in candidates}
        # the group that already belongs to this source wins (also over a bare group before it)
        for c, g in groups.items():
            if g is not None and g.attrs.get("source") == source:
                return c
        attrs = {"name": name, "source": source, "kind": kind, "layout_version": layout.LAYOUT_VERSION,
                 "created": utc_now()}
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
                except zarr.errors.ContainsGroupError:  # created meanwhile (stores without a claim lock or lease)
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
    def _lock(self, filename: str, what: str) -> "_lock.FileLock | _lease.ObjectLease | None":
        return _store_lock(self.url, filename, what, probe=not self.read_only)

    def video_lock(self, video_id: str) -> "_lock.FileLock | _lease.ObjectLease | None":
        """The lock of ``video_id``'s writers (``<store>.locks/<video_id>.lock``): a lock file, on S3 a
        lease object; None for other fsspec URLs (no exclusion: see the README, "Concurrent runs")."""
        return self._lock(f"{video_id}.lock", f"video {video_id!r} in store {redact_url(self.url)!r}")

    @contextlib.contextmanager
    def lock_video(
        self, video_id: str, timeout: float | None = None, on_wait: Callable[[str], None] | None = None
    ) -> Iterator[None]:
        """Hold the lock of ``video_id``'s writers for the ``with`` block (a no-op where there is none).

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
                             f"{oserror_text(exc)}") from exc
        if isinstance(lk, _lease.ObjectLease):  # this process's writers of the video check it (fencing)
            _lease.register(self.url, video_id, lk)
        try:
            yield
        finally:
            if isinstance(lk, _lease.ObjectLease):
                _lease.unregister(self.url, video_id, lk)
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
