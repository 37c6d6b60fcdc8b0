"""Exclusive writers of one video in a local store: one lock file per video beside the store.

``<store>.locks/<video_id>.lock`` (and ``<store>.locks/claim.lock`` for creating video groups) is
locked with ``fcntl.flock``; the holder writes its pid, host, start time and command into the
file. The kernel releases a ``flock`` when its holder dies (SIGKILL included), so a lock left by a
killed run is recovered by the next run at once; the file itself stays (deleting a lock file
while another process waits on it would let two processes hold "the" lock).

The locks live beside the store, not inside it, so that plain Zarr readers of the store never
see them. ``s3://`` stores get lease objects instead (``depthsync_storage.lease``); other fsspec URLs
get no lock: see the README ("Concurrent runs").
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import json
import os
import socket
import stat
import sys
import time
from typing import Any, Callable, Iterator

from depthsync_storage.redact import redact_text

try:  # POSIX
    import fcntl
except ImportError:  # pragma: no cover - Windows: no locks (documented)
    fcntl = None  # type: ignore[assignment]

#: environment variable: seconds a run waits for another run of the same video (unset: wait
#: without limit; 0: stop at once with "video X is in use by process N since T")
TIMEOUT_ENV = "DEPTHSYNC_LOCK_TIMEOUT"


class LockError(Exception):
    """Base of lock failures (the store module turns them into ``StoreError``)."""


def lock_dir(store_url: str) -> str:
    """The folder of a local store's lock files: ``<store>.locks`` beside the store folder, keyed by
    the store's real path, so that a store reached through a symbolic link takes the same locks."""
    return os.path.realpath(os.path.normpath(store_url)) + ".locks"


#: how lock files are opened: never through a symbolic link (a planted link would have the holder
#: truncate and overwrite the file it points to)
_OPEN_FLAGS = os.O_RDWR | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)


def _open_lock_file(path: str, create: bool) -> int:
    """A descriptor of the lock file ``path``, opened for writing (``flock`` on it then needs write
    access, which only the owner has: lock files are created 0600), refusing a symbolic link, a
    file that is not a regular one or one with other hard links, with an ``OSError`` that says so
    (one line). An older lock file of this user open to others is narrowed to 0600."""
    try:
        fd = os.open(path, _OPEN_FLAGS | (os.O_CREAT if create else 0), 0o600)
    except OSError as exc:
        if exc.errno == errno.ELOOP or os.path.islink(path):
            raise OSError(errno.ELOOP, "the lock file is a symbolic link: refused (lock files are never "
                          "followed); remove it", path) from None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            raise OSError(errno.EPERM, "the lock file is not a plain file of its own (a special file or a hard "
                          "link): refused; remove it", path)
        if st.st_uid == os.getuid() and stat.S_IMODE(st.st_mode) & 0o077:
            os.fchmod(fd, 0o600)
    except BaseException:
        os.close(fd)
        raise
    return fd


def timeout_from_env(default: float | None = None) -> float | None:
    """``DEPTHSYNC_LOCK_TIMEOUT`` in seconds (None: no limit); a value that is not a number raises."""
    text = os.environ.get(TIMEOUT_ENV, "").strip()
    if not text:
        return default
    if text.lower() in ("none", "inf", "infinite", "forever"):
        return None
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{TIMEOUT_ENV}={text!r}: expected seconds (a number >= 0) or 'none'") from None
    if value < 0:
        raise ValueError(f"{TIMEOUT_ENV}={text!r}: expected seconds (a number >= 0) or 'none'")
    return value


def pid_alive(pid: int) -> bool:
    """Whether a process of this id exists on this host."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, another user's
        return True
    return True


def parse_holder(text: str | bytes) -> dict[str, Any] | None:
    """A lock's holder record from its JSON text; None when empty or not a JSON object."""
    try:
        info = json.loads(text) if text.strip() else None
    except ValueError:
        return None
    return info if isinstance(info, dict) else None


def now_local() -> str:
    """The local time to the second, with its UTC offset (the holder records' times)."""
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def holder_record() -> dict[str, Any]:
    """Who holds a lock: this process's pid, host, start time of the hold and command line."""
    return {"pid": os.getpid(), "host": socket.gethostname(), "started": now_local(),
            "command": redact_text(" ".join(sys.argv))[:300]}


def describe_holder(what: str, holder: dict[str, Any] | None, where: str) -> str:
    """"video X is in use by process N [on host H] since T (WHERE)" from a holder record."""
    if not holder:
        return f"{what} is in use by another process ({where})"
    host = holder.get("host")
    here = host == socket.gethostname()
    return (f"{what} is in use by process {holder.get('pid')}"
            f"{'' if here or not host else f' on host {host}'} since {holder.get('started')} ({where})")


class Holding:
    """What the lock and the lease share: the wait of ``acquire`` and ``hold()``, its ``with`` form."""

    def _wait(self, attempt: Callable[[], bool], timeout: float | None,
              on_wait: Callable[[dict[str, Any] | None], None] | None, poll: float) -> None:
        """Call ``attempt`` until it succeeds, ``on_wait(holder)`` once before the first wait; past
        ``timeout`` seconds (None: no limit, 0: one try) a ``LockError`` naming the holder."""
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        waited = False
        while not attempt():
            holder = self.holder()  # type: ignore[attr-defined]
            if deadline is not None and time.monotonic() >= deadline:
                raise LockError(self.describe(holder))  # type: ignore[attr-defined]
            if not waited:
                waited = True
                if on_wait is not None:
                    on_wait(holder)
            time.sleep(poll)

    @contextlib.contextmanager
    def hold(self, timeout: float | None = None, on_wait=None) -> Iterator["Holding"]:
        self.acquire(timeout, on_wait)  # type: ignore[attr-defined]
        try:
            yield self
        finally:
            self.release()  # type: ignore[attr-defined]


class FileLock(Holding):
    """One exclusive lock file. ``acquire`` waits up to ``timeout`` seconds (None: no limit, 0:
    one try), calling ``on_wait(holder)`` once when it has to wait; ``holder()`` reads who holds it."""

    def __init__(self, path: str, what: str):
        self.path = path
        self.what = what  # e.g. "video 'clip'" (for messages)
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def holder(self) -> dict[str, Any] | None:
        """The holder's record (pid, host, started, command) as last written, None when unreadable/empty."""
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0)
                         | getattr(os, "O_CLOEXEC", 0))
        except OSError:
            return None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            return None
        with os.fdopen(fd, encoding="utf-8", errors="replace") as f:
            text = f.read(65536)
        return parse_holder(text)

    def describe(self, holder: dict[str, Any] | None) -> str:
        return describe_holder(self.what, holder, f"lock {self.path}")

    def _try(self, fd: int) -> bool:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except OSError as exc:
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                return False
            raise

    def acquire(self, timeout: float | None = None, on_wait: Callable[[dict[str, Any] | None], None] | None = None,
                poll: float = 0.1) -> "FileLock":
        if self._fd is not None:
            raise LockError(f"{self.what}: lock {self.path} is already held by this object")
        if fcntl is None:  # pragma: no cover
            return self
        folder = os.path.dirname(self.path)
        if not os.path.isdir(folder):
            os.makedirs(folder, mode=0o700, exist_ok=True)  # this process creates it: private
        fd = _open_lock_file(self.path, create=True)
        try:
            self._wait(lambda: self._try(fd), timeout, on_wait, poll)
            info = holder_record()
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(info).encode(), 0)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        return self

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            os.ftruncate(fd, 0)  # nobody holds it: the file says so
        except OSError:
            pass
        finally:
            try:
                fcntl.flock(fd, fcntl.LOCK_UN)
            finally:
                os.close(fd)

    def is_locked(self) -> bool:
        """Whether another holder has it now (one non-blocking try, released at once)."""
        if fcntl is None or not os.path.lexists(self.path):
            return False
        try:
            fd = _open_lock_file(self.path, create=False)
        except OSError as exc:
            if exc.errno in (errno.ELOOP, errno.EPERM):  # not a lock file (a planted link): nobody holds it
                return False
            raise
        try:
            if self._try(fd):
                fcntl.flock(fd, fcntl.LOCK_UN)
                return False
            return True
        finally:
            os.close(fd)
