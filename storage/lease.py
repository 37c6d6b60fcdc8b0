"""Exclusive writers of one video in an S3 store: a lease object per video beside the store.

``s3://bucket/<store>.locks/<video_id>.lock`` (and ``claim.lock``) is the object-store counterpart of
:class:`depthsync_storage.lock.FileLock`, with the same methods (``acquire``, ``release``, ``hold``,
``holder``, ``is_locked``). An object store has no ``flock`` and no atomic rename, but S3 has
conditional writes, and they are enough for a lease:

- **acquire**: ``PutObject`` with ``If-None-Match: *`` creates the lease object only if there is none;
  it holds the holder's record (pid, host, start time, command, a fresh token, the lease length).
- **renew**: while held, a thread rewrites the object every quarter of the lease with ``If-Match`` on
  the ETag it wrote last, so the write fails if anyone else has replaced it.
- **a dead holder**: nothing renews its lease. A waiter takes the object over (``If-Match`` on the
  stale ETag, so of two waiters one wins) once it has not changed for a whole lease: by the server's
  clock (the ``Date`` of a ``HeadObject`` minus the object's ``Last-Modified``) or, failing that, by
  the waiter's own watch of the ETag; at once when the holder's record names a process of this
  machine (host name, boot id and PID namespace: containers on one host share the first two) that no
  longer runs (its pid and start time, so a reused pid does not count). A run killed with SIGKILL is
  therefore taken over at once by a run in the same container, and one lease later
  (``DEPTHSYNC_LEASE_SECONDS``, default 60) by a run elsewhere.
- **release**: ``DeleteObject`` with ``If-Match``, so a holder that lost its lease does not delete the
  new holder's.

A holder stops writing before it can have lost the lease: renewals have a client timeout, and once it
has not renewed for half a lease (a stalled process, a hung connection, a network outage) it says so once
on stderr (``lost``) and its writers raise :class:`~depthsync_storage.base.LeaseLost` at their next write
(``check``). Publication is fenced: every acquisition gets a fencing token larger than the one it
replaced (``fence``, kept in the lease object), every completion record written under the lease carries
it, and before a record is set the holder asks the service whether the lease object is still the one it
wrote last (``confirm``: ``If-Match`` on its ETag), refusing otherwise. :func:`register` makes a lease the
one its process's writers of that video check (``DepthStore.lock_video`` does).

Some S3-compatible services ignore the conditional headers. :func:`conditional_writes` probes a bucket
once per process (on one probe object: a second create must fail, and so must a put and a delete with
``If-Match`` on another ETag, while those on its own ETag go through); where one does not, the store runs
without exclusion, as before, with one warning. A transient error (no answer, a 5xx, throttling) is
tried again and never remembered as a "no". ``DEPTHSYNC_OBJECT_LOCKS=0`` turns leases off.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import email.utils
import json
import os
import socket
import sys
import threading
import time
import uuid
from typing import Any, Callable

from depthsync_storage.base import LeaseLost
from depthsync_storage.lock import Holding, LockError, describe_holder, holder_record, now_local, parse_holder

#: environment variable: the lease length in seconds (a holder renews every quarter of it)
LEASE_ENV = "DEPTHSYNC_LEASE_SECONDS"
#: environment variable: ``0``/``off`` runs object stores without leases (as before leases existed)
ENABLE_ENV = "DEPTHSYNC_OBJECT_LOCKS"
DEFAULT_LEASE_S = 60.0

_PROBED: dict[str, bool] = {}
_PROBE_LOCK = threading.Lock()


#: the shortest lease: ages are read from the service's clock in whole seconds, and a holder renews every quarter
MIN_LEASE_S = 2.0

#: the leases this process holds now, by (store URL, video id): its writers of that video ask theirs
_HELD: dict[tuple[str, str], "ObjectLease"] = {}
_HELD_LOCK = threading.Lock()


def register(store_url: str, video_id: str, lease: "ObjectLease") -> None:
    """Make ``lease`` the one this process's writers of ``video_id`` in ``store_url`` check (see :func:`held`)."""
    with _HELD_LOCK:
        _HELD[(store_url, video_id)] = lease


def unregister(store_url: str, video_id: str, lease: "ObjectLease") -> None:
    with _HELD_LOCK:
        if _HELD.get((store_url, video_id)) is lease:
            del _HELD[(store_url, video_id)]


def held(store_url: str, video_id: str) -> "ObjectLease | None":
    """The lease this process holds on ``video_id`` in ``store_url`` (None: none, e.g. a local store)."""
    return _HELD.get((store_url, video_id))


def lease_seconds() -> float:
    """``DEPTHSYNC_LEASE_SECONDS`` (default 60); a value that is not a number of at least 2 raises."""
    text = os.environ.get(LEASE_ENV, "").strip()
    if not text:
        return DEFAULT_LEASE_S
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value >= MIN_LEASE_S or value == float("inf"):
        raise ValueError(f"{LEASE_ENV}={text!r}: expected the lease length in seconds (a number >= {MIN_LEASE_S:g}; "
                         "ages are read from the service's clock in whole seconds)")
    return value


def leases_enabled() -> bool:
    return os.environ.get(ENABLE_ENV, "").strip().lower() not in ("0", "off", "false", "no")


def supports(url: str) -> bool:
    """Whether ``url`` is a store leases apply to (S3 URLs)."""
    return url.split("://", 1)[0].lower() in ("s3", "s3a")


def lock_url(store_url: str, filename: str) -> str:
    """``<store>.locks/<filename>`` beside the store (outside its prefix: zarr readers never list it)."""
    return store_url.rstrip("/") + ".locks/" + filename


def _filesystem(url: str):
    import fsspec.core

    fs, path = fsspec.core.url_to_fs(url)
    return fs, path


def _split(path: str) -> tuple[str, str]:
    bucket, _, key = path.partition("/")
    return bucket, key


def _code(exc: BaseException) -> str:
    """The S3 error code behind an s3fs exception ('' when there is none)."""
    for e in (exc, getattr(exc, "__cause__", None)):
        response = getattr(e, "response", None)
        if isinstance(response, dict):
            err = response.get("Error") or {}
            return str(err.get("Code") or response.get("ResponseMetadata", {}).get("HTTPStatusCode", ""))
    if isinstance(exc, FileExistsError):
        return "PreconditionFailed"
    if isinstance(exc, FileNotFoundError):
        return "NoSuchKey"
    return ""


def _conflict(exc: BaseException) -> bool:
    """A condition that did not hold: 412 (or 409, a concurrent conditional write)."""
    return _code(exc) in ("PreconditionFailed", "412", "ConditionalRequestConflict", "409")


def _missing(exc: BaseException) -> bool:
    return isinstance(exc, FileNotFoundError) or _code(exc) in ("NoSuchKey", "404", "NotFound")


#: the waits between tries of one probe request that met a transient error (no answer, 5xx, throttling)
_PROBE_DELAYS = (0.2, 0.5, 1.0, 2.0)
_TRANSIENT = ("SlowDown", "RequestTimeout", "ServiceUnavailable", "InternalError", "Throttling",
              "ThrottlingException", "TooManyRequests", "429", "500", "502", "503", "504")
#: an ETag no object has (the probe's "If-Match on the wrong object" must fail)
_NO_ETAG = '"00000000000000000000000000000000"'


def _transient(exc: BaseException) -> bool:
    """An error that says nothing about the service's conditions: no answer at all (a reset, a
    timeout), a 5xx other than 501, throttling. Asking again may get a definite answer."""
    if isinstance(exc, (PermissionError, FileNotFoundError, FileExistsError)) or _conflict(exc):
        return False
    code = _code(exc)
    if code in _TRANSIENT:
        return True
    if code:
        return False
    # no answer from the service: a reset, a timeout, a refused connection (botocore's own classes too)
    return isinstance(exc, OSError) or type(exc).__module__.split(".")[0] in ("botocore", "aiohttp", "urllib3")


class _NoAnswer(OSError):
    """A probe request that met only transient errors: nothing is known about the conditions."""


def _probe_call(fs: Any, op: str, **kw: Any) -> dict[str, Any]:
    """``fs.call_s3(op, **kw)``, tried again after a transient error; when they persist, :class:`_NoAnswer`."""
    for delay in (*_PROBE_DELAYS, None):
        try:
            return fs.call_s3(op, **kw)
        except Exception as exc:
            if not _transient(exc):
                raise
            if delay is None:
                raise _NoAnswer(f"the conditional-write probe got no definite answer "
                                f"({_code(exc) or type(exc).__name__}: {' '.join(str(exc).split())}) "
                                f"after {len(_PROBE_DELAYS) + 1} tries") from exc
            time.sleep(delay)
    raise AssertionError("unreachable")  # pragma: no cover


def _says_no(exc: BaseException) -> bool:
    """The service answered, and refused the request for a reason other than permission (e.g. 501
    NotImplemented, 400 InvalidArgument for a header it does not take): a definite answer."""
    return not isinstance(exc, (_NoAnswer, PermissionError)) and bool(_code(exc))


def _refused(fs: Any, op: str, **kw: Any) -> bool:
    """Whether a request whose condition does not hold is refused (412/409). False when it went
    through or the service does not take the condition; no answer or no permission is raised."""
    try:
        _probe_call(fs, op, **kw)
    except Exception as exc:
        if _conflict(exc):
            return True
        if _says_no(exc):
            return False
        raise
    return False


def _granted(fs: Any, op: str, **kw: Any) -> dict[str, Any] | None:
    """The answer to a request whose condition holds; None when the service refused it anyway."""
    try:
        return _probe_call(fs, op, **kw)
    except Exception as exc:
        if _conflict(exc) or _says_no(exc):
            return None
        raise


def _honours_conditions(fs: Any, bucket: str, key: str) -> bool:
    """The probe on one fresh object: every condition the leases use must hold as S3 holds it."""
    obj = {"Bucket": bucket, "Key": key}
    etag = _probe_call(fs, "put_object", **obj, Body=b"probe")["ETag"]
    # acquire: a second create must fail
    if not _refused(fs, "put_object", **obj, Body=b"again", IfNoneMatch="*"):
        return False
    # renew, take over, confirm: a write on another ETag must fail, one on the current ETag must not
    if not _refused(fs, "put_object", **obj, Body=b"again", IfMatch=_NO_ETAG):
        return False
    renewed = _granted(fs, "put_object", **obj, Body=b"renewed", IfMatch=etag)
    if renewed is None:
        return False
    # release: a delete on another ETag must fail, one on the current ETag must not
    if not _refused(fs, "delete_object", **obj, IfMatch=_NO_ETAG):
        return False
    return _granted(fs, "delete_object", **obj, IfMatch=renewed["ETag"]) is not None


def conditional_writes(store_url: str) -> bool:
    """Whether the bucket of ``store_url`` honours the conditions the leases use: ``If-None-Match`` on
    put, ``If-Match`` on put and on delete. Only a definite answer is kept for the rest of the process;
    a transient error is tried again (:data:`_PROBE_DELAYS`) and, if it persists, raised as OSError
    (the next store open probes afresh), so one bad moment does not run a process without leases."""
    fs, path = _filesystem(lock_url(store_url, f".probe-{uuid.uuid4().hex}"))
    bucket, key = _split(path)
    with _PROBE_LOCK:
        if bucket in _PROBED:
            return _PROBED[bucket]
        try:
            ok = _honours_conditions(fs, bucket, key)
        finally:
            with contextlib.suppress(Exception):
                fs.call_s3("delete_object", Bucket=bucket, Key=key)
        _PROBED[bucket] = ok
        return ok


def _boot_id() -> str | None:
    try:
        with open("/proc/sys/kernel/random/boot_id", encoding="ascii") as f:
            return f.read().strip() or None
    except OSError:
        return None


def _proc_start(pid: int) -> str | None:
    """A process's start time in clock ticks since boot (``/proc/PID/stat`` field 22), None if unknown."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            text = f.read()
    except OSError:
        return None
    fields = text[text.rfind(")") + 2:].split()
    return fields[19] if len(fields) > 19 else None


def _pid_namespace() -> str | None:
    """This process's PID namespace (``pid:[4026531836]``), None where ``/proc`` does not say."""
    try:
        return os.readlink("/proc/self/ns/pid") or None
    except OSError:
        return None


def dead_here(holder: dict[str, Any] | None) -> bool:
    """Whether ``holder`` is certainly a process of this machine that no longer runs.

    Certain only when the record names this host, this boot and this PID namespace (two containers on
    one host share the host name and the boot id, and a pid means nothing across namespaces), and its
    pid is gone or runs a process started at another time (a reused pid). Any part unknown or different
    (another machine or container, no ``/proc``, a record from before namespaces were recorded) gives
    False: then only the lease's expiry frees it."""
    if not holder or holder.get("host") != socket.gethostname():
        return False
    boot, pid, start = holder.get("boot_id"), holder.get("pid"), holder.get("proc_start")
    if not boot or boot != _boot_id() or not isinstance(pid, int) or not start:
        return False
    ns = holder.get("pid_ns")
    if not ns or ns != _pid_namespace():
        return False
    return _proc_start(pid) != start


class ObjectLease(Holding):
    """One lease object. ``acquire(timeout, on_wait)`` waits up to ``timeout`` seconds (None: no limit,
    0: one try), calling ``on_wait(holder)`` once when it has to wait."""

    def __init__(self, url: str, what: str, lease_s: float | None = None):
        self.path = url  # the lease object's URL (for messages, like FileLock.path)
        self.what = what
        self.lease_s = float(lease_s) if lease_s is not None else lease_seconds()
        self._fs, p = _filesystem(url)
        self._bucket, self._key = _split(p)
        self._etag: str | None = None
        self._record: dict[str, Any] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lost = False
        self._seen: tuple[str, float] | None = None  # (etag, monotonic time first seen) of another holder
        self._writes = 0
        #: the fencing token of this holding (larger than its predecessor's; carried by the records written under it)
        self.fence = 0
        self._last_ok = 0.0  # monotonic time of the last write of the object that went through
        self._renewing = threading.Lock()  # one renewal (or confirmation) at a time, so ETags follow each other
        self._timed_fs: Any = None

    # ------------------------------------------------------------------ state
    @property
    def held(self) -> bool:
        return self._etag is not None

    @property
    def lost(self) -> bool:
        """Whether renewals failed for a whole lease or another holder replaced the object."""
        return self._lost

    def _s3(self, op: str, **kw: Any) -> dict[str, Any]:
        fs = kw.pop("fs", None) or self._fs
        return fs.call_s3(op, Bucket=self._bucket, Key=self._key, **kw)

    def _client_timeout(self) -> float:
        """How long a renewal may take: a quarter of the lease, at least a second."""
        return max(1.0, self.lease_s / 4)

    def _renewal_fs(self) -> Any:
        """A client of the same service whose requests time out (:meth:`_client_timeout`, no retries), so a
        renewal that hangs fails instead of holding the renewals back; the shared client where it cannot be
        made."""
        if self._timed_fs is None:
            t = self._client_timeout()
            try:
                opts = dict(getattr(self._fs, "storage_options", {}) or {})
                opts.pop("skip_instance_cache", None)
                config = {**dict(opts.pop("config_kwargs", None) or {}), "connect_timeout": t, "read_timeout": t,
                          "retries": {"max_attempts": 1}}
                self._timed_fs = type(self._fs)(skip_instance_cache=True, config_kwargs=config, **opts)
            except Exception:
                self._timed_fs = self._fs
        return self._timed_fs

    def _head(self) -> tuple[str, float | None] | None:
        """(ETag, seconds since it was last written by the server's clock) or None if absent."""
        try:
            r = self._s3("head_object")
        except Exception as exc:
            if _missing(exc):
                return None
            raise
        age = None
        date = (r.get("ResponseMetadata") or {}).get("HTTPHeaders", {}).get("date")
        last = r.get("LastModified")
        if date and isinstance(last, _dt.datetime):
            with contextlib.suppress(Exception):
                age = (email.utils.parsedate_to_datetime(date) - last).total_seconds()
        return r["ETag"], age

    def holder(self) -> dict[str, Any] | None:
        """The holder's record (pid, host, started, command, lease_s), None when absent or unreadable."""
        try:
            data = self._fs.cat_file(f"{self._bucket}/{self._key}")
        except Exception:
            return None
        return parse_holder(data)

    def describe(self, holder: dict[str, Any] | None) -> str:
        renew = float((holder or {}).get("lease_s") or self.lease_s) / 4
        return describe_holder(self.what, holder, f"lease {self.path}, renewed every {renew:g} s")

    def _stale(self, etag: str, age: float | None, holder: dict[str, Any] | None) -> bool:
        if dead_here(holder):
            return True
        lease = float((holder or {}).get("lease_s") or self.lease_s)
        now = time.monotonic()
        if self._seen is None or self._seen[0] != etag:
            self._seen = (etag, now)
        watched = now - self._seen[1]
        return (age is not None and age > lease) or watched > lease

    # ------------------------------------------------------------------ acquire / release
    def _body(self) -> bytes:
        """The record with the renewal's time and count (the count makes every write's bytes, and so its
        ETag, new: a waiter watching an unchanged ETag never mistakes two renewals in one second for none)."""
        assert self._record is not None
        self._writes += 1
        return json.dumps({**self._record, "renewed": now_local(), "writes": self._writes}).encode()

    def _fence_after(self, previous: Any) -> int:
        """The fencing token of a new holding: larger than ``previous`` (the replaced holder's) and than any
        earlier holding's (milliseconds of the clock, so a lease created after a release counts up too)."""
        base = previous if isinstance(previous, int) and not isinstance(previous, bool) else 0
        return max(base + 1, int(time.time() * 1000))

    def _try(self) -> bool:
        """One attempt: create the object, or take a stale one over. True when held."""
        assert self._record is not None
        self._record["fence"] = self._fence_after(None)
        try:
            r = self._s3("put_object", Body=self._body(), IfNoneMatch="*")
            self._etag = r["ETag"]
            self.fence = self._record["fence"]
            self._last_ok = time.monotonic()
            return True
        except Exception as exc:
            if not _conflict(exc):
                raise
        head = self._head()
        if head is None:
            return False  # released meanwhile: the next attempt creates it
        etag, age = head
        previous = self.holder()
        if not self._stale(etag, age, previous):
            return False
        self._record["fence"] = self._fence_after((previous or {}).get("fence"))
        try:
            r = self._s3("put_object", Body=self._body(), IfMatch=etag)
        except Exception as exc:
            if _conflict(exc) or _missing(exc):
                return False  # renewed, released or taken by another waiter
            raise
        self._etag = r["ETag"]
        self.fence = self._record["fence"]
        self._last_ok = time.monotonic()
        return True

    def acquire(self, timeout: float | None = None, on_wait: Callable[[dict[str, Any] | None], None] | None = None,
                poll: float = 0.25) -> "ObjectLease":
        if self._etag is not None:
            raise LockError(f"{self.what}: lease {self.path} is already held by this object")
        self._record = {**holder_record(), "token": uuid.uuid4().hex, "lease_s": self.lease_s,
                        "boot_id": _boot_id(), "pid_ns": _pid_namespace(), "proc_start": _proc_start(os.getpid())}
        self._lost = False
        self._seen = None
        self._wait(self._try, timeout, on_wait, min(poll, self.lease_s / 8))
        self._stop.clear()
        self._thread = threading.Thread(target=self._renew_loop, name=f"depthsync-lease-{self._key}", daemon=True)
        self._thread.start()
        return self

    def _renew_once(self) -> None:
        """One renewal: ``If-Match`` on the ETag written last, through the client with a timeout; raises what
        the service (or the timeout) raised. Called with ``_renewing`` held."""
        etag = self._etag
        if etag is None:
            return
        r = self._s3("put_object", Body=self._body(), IfMatch=etag, fs=self._renewal_fs())
        if self._etag == etag:
            self._etag = r["ETag"]
        self._last_ok = time.monotonic()

    def _renew_loop(self) -> None:
        interval = self.lease_s / 4
        while not self._stop.wait(interval):
            if self._etag is None or self._lost:
                return
            try:
                with self._renewing:
                    self._renew_once()
            except Exception as exc:
                if _conflict(exc) or _missing(exc):
                    self._mark_lost("another process replaced it")
                    return
                if time.monotonic() - self._last_ok > self.lease_s / 2:
                    self._mark_lost(f"not renewed for {self.lease_s / 2:g} s ({exc})")
                    return

    def _lost_error(self, why: str, doing: str) -> LeaseLost:
        return LeaseLost(f"{self.what}: lost its lease {self.path} ({why}); stopped before {doing}, which another "
                         "run may be writing now")

    def check(self, doing: str = "writing") -> None:
        """Raise :class:`LeaseLost` unless this holding still stands for the next write: not lost, and renewed
        within half a lease (past that, one renewal now, unless one is hanging). A waiter takes a lease over
        only once it has not been renewed for a whole lease, so a write checked here is a holder's."""
        if self._lost:
            raise self._lost_error("it was lost earlier", doing)
        margin = self.lease_s / 2
        if time.monotonic() - self._last_ok > margin:
            if self._renewing.acquire(timeout=self._client_timeout() + 0.5):
                try:
                    self._renew_once()
                except Exception as exc:
                    if _conflict(exc) or _missing(exc):
                        self._mark_lost("another process replaced it")
                finally:
                    self._renewing.release()
            if self._lost or time.monotonic() - self._last_ok > margin:
                self._mark_lost(f"not renewed for {margin:g} s")
                raise self._lost_error(f"not renewed for {margin:g} s", doing)

    def confirm(self, doing: str = "setting a completion record") -> None:
        """:meth:`check`, then ask the service whether the lease object is still the one this holder wrote last
        (``If-Match`` on its ETag: this holding's record, token and fence); else :class:`LeaseLost`. Called
        before a completion record is set: the record is then written by the current holder, within half a
        lease of the confirmation, before any waiter may take the lease over."""
        self.check(doing)
        if not self._renewing.acquire(timeout=self._client_timeout() + 0.5):
            raise self._lost_error("a renewal is hanging", doing)
        try:
            etag = self._etag
            try:  # the ETag this holder wrote last is still the object's: its record, its token
                found = None if etag is None else self._s3("head_object", IfMatch=etag,
                                                           fs=self._renewal_fs())["ETag"]
            except Exception as exc:
                if not (_conflict(exc) or _missing(exc)):
                    raise self._lost_error(f"cannot read it back: {exc}", doing) from exc
                found = None
        finally:
            self._renewing.release()
        if found is None or found != etag:
            self._mark_lost("another process holds it now")
            raise self._lost_error("another process holds it now", doing)

    def _mark_lost(self, why: str) -> None:
        if not self._lost:
            self._lost = True
            print(f"depthsync: warning: {self.what}: lost its lease {self.path}: {why}; another run may now "
                  f"write this video: this one stops writing it and sets no completion record",
                  file=sys.stderr, flush=True)

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
            self._thread = None
        etag, self._etag = self._etag, None
        if etag is None or self._lost:
            return
        try:
            self._s3("delete_object", IfMatch=etag)
        except Exception as exc:
            if _conflict(exc) or _missing(exc):
                return  # taken over: the object is another holder's now
            # a service without conditional deletes: delete only if it is still the one this holder wrote
            head = self._head()
            if head is not None and head[0] == etag:
                with contextlib.suppress(Exception):
                    self._s3("delete_object")

    def is_locked(self) -> bool:
        """Whether another holder has a live lease now (one look; a stale lease counts as free)."""
        head = self._head()
        if head is None:
            return False
        _, age = head
        holder = self.holder()
        if dead_here(holder):
            return False
        lease = float((holder or {}).get("lease_s") or self.lease_s)
        return age is None or age <= lease
