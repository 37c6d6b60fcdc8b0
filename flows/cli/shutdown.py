"""Prefect's temporary server, with its output in a log file, and the order a command ends in.

Without ``PREFECT_API_URL`` Prefect starts a temporary API server in a subprocess (uvicorn over a
SQLite database) that inherits the command's stderr. When it is stopped it can print tracebacks of
its own while the command has already worked (``sqlalchemy.pool ... Exception during reset``,
``task_run_recorder - Error flushing 1 events``: its services are cancelled mid-write, more often
when two such servers share one database). Those are the server's diagnostics, not the user's:

- :func:`install_server_log` puts this module's :class:`LoggedServer` in the place of Prefect's
  temporary-server singleton before any flow asks for it, so the one server Prefect (and
  ``collection.api_for_workers``) starts writes its stdout and stderr to :func:`server_log_path`
  (``DEPTHSYNC_SERVER_LOG``, default ``~/.cache/depthsync/prefect-server.log``, private to the
  user, started afresh past 8 MiB) instead of the terminal.
- :func:`shutdown` ends a command in order: the clients' queued logs and events sent while the
  server is still up, then the server stopped (SIGTERM, then SIGKILL after 10 s), then, as the
  interpreter tears down what is left (an unclosed aiohttp session of s3fs, a handler on a stream
  closed meanwhile), no ``--- Logging error ---`` tracebacks on the user's stream.
"""
from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

SERVER_LOG_ENV = "DEPTHSYNC_SERVER_LOG"
#: a log past this size is moved to ``<log>.1`` when a server starts, so it cannot grow without end
MAX_LOG_BYTES = 8 * 2**20


def server_log_path() -> Path:
    """Where the temporary server writes its output: ``$DEPTHSYNC_SERVER_LOG``, else
    ``~/.cache/depthsync/prefect-server.log``."""
    path = os.environ.get(SERVER_LOG_ENV)
    return Path(path) if path else Path.home() / ".cache" / "depthsync" / "prefect-server.log"


def open_server_log() -> tuple[Any, Path]:
    """The log opened for appending (0600, never through a symbolic link, in a folder created 0700);
    a private temporary file where that cannot be."""
    path = server_log_path()
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        try:
            if path.stat().st_size > MAX_LOG_BYTES and not path.is_symlink():
                os.replace(path, path.with_name(path.name + ".1"))
        except FileNotFoundError:
            pass
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o600)
        return os.fdopen(fd, "a", buffering=1), path
    except OSError:
        import tempfile

        fd, name = tempfile.mkstemp(prefix="depthsync-prefect-server-", suffix=".log")
        return os.fdopen(fd, "a", buffering=1), Path(name)


def _server_class():
    from prefect.server.api.server import SubprocessASGIServer

    class LoggedServer(SubprocessASGIServer):
        """Prefect's temporary server with its stdout and stderr in :func:`server_log_path`."""

        log_path: Path | None = None

        def _run_uvicorn_command(self) -> subprocess.Popen[Any]:
            import types

            from prefect.server.api import server as server_module

            log, self.log_path = open_server_log()

            def popen(*args: Any, **kwargs: Any) -> subprocess.Popen[Any]:
                kwargs.setdefault("stdin", subprocess.DEVNULL)
                kwargs.setdefault("stdout", log)
                kwargs.setdefault("stderr", subprocess.STDOUT)
                return subprocess.Popen(*args, **kwargs)

            # Prefect's method calls ``subprocess.Popen`` through its module's name ``subprocess``: that
            # name, not the subprocess module, answers with the log file for the one call
            server_module.subprocess = types.SimpleNamespace(**{**vars(subprocess), "Popen": popen})
            try:
                return super()._run_uvicorn_command()
            finally:
                server_module.subprocess = subprocess
                log.close()  # (the server holds its own copy of the descriptor)

        def start(self, timeout: int | None = None) -> None:
            try:
                super().start(timeout)
            except RuntimeError as exc:
                raise RuntimeError(f"{' '.join(str(exc).split())} (its output: {self.log_path})") from None

    return LoggedServer


def install_server_log() -> bool:
    """Make Prefect's temporary server (when this process will use one: ``PREFECT_API_URL`` unset)
    write to the log file. False when there is nothing to do: an API URL is set, or a server is
    already running or installed."""
    from prefect.settings import get_current_settings

    if get_current_settings().api.url or os.environ.get("PREFECT_API_URL"):
        return False
    from prefect.server.api.server import SubprocessASGIServer

    if None in SubprocessASGIServer._instances:  # one already chosen (ours, or Prefect's own running)
        return False
    _server_class()()  # registers itself as the instance ``SubprocessASGIServer()`` returns
    return True


class _InstallOnImport:
    """A ``sys.meta_path`` finder that runs :func:`install_server_log` right after Prefect's server module
    is first imported (which Prefect does only to start its temporary server): importing it costs 2.6 s,
    which a command answered from the store does not pay."""

    NAME = "prefect.server.api.server"

    def find_spec(self, fullname: str, path: Any = None, target: Any = None):
        if fullname != self.NAME:
            return None
        import importlib.util

        sys.meta_path.remove(self)
        try:
            spec = importlib.util.find_spec(fullname)
        finally:
            sys.meta_path.insert(0, self)
        if spec is None or spec.loader is None:
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_install(module: Any) -> None:
            exec_module(module)
            if self in sys.meta_path:
                sys.meta_path.remove(self)
            try:
                install_server_log()
            except Exception:  # the server then writes where Prefect puts it: a run is not stopped for that
                pass

        spec.loader.exec_module = exec_then_install  # type: ignore[method-assign]
        return spec


def install_server_log_on_use() -> None:
    """:func:`install_server_log` now if Prefect's server module is loaded, else when it is."""
    if "prefect.server.api.server" in sys.modules:
        install_server_log()
    elif not any(isinstance(f, _InstallOnImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _InstallOnImport())


def running_servers() -> list[Any]:
    """Prefect's temporary servers this process started and has not stopped."""
    server_module = sys.modules.get("prefect.server.api.server")
    if server_module is None:
        return []
    return [s for s in list(server_module.SubprocessASGIServer._instances.values())
            if getattr(s, "server_process", None) is not None]


def drain_clients(timeout: float = 5.0) -> None:
    """Send (or drop, after ``timeout``) Prefect's queued logs and events."""
    if "prefect" not in sys.modules:
        return
    try:
        from prefect.events.worker import EventsWorker
        from prefect.logging.handlers import APILogWorker

        for worker in (APILogWorker, EventsWorker):
            worker.drain_all(timeout=timeout)
    except Exception:  # a client that cannot drain is dropped: the command's result stands
        pass


def stop_servers(grace: float = 10.0) -> None:
    """Stop each running temporary server: SIGTERM, then SIGKILL after ``grace`` seconds."""
    for server in running_servers():
        proc = server.server_process
        try:
            proc.terminate()
            try:
                proc.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        except OSError:
            pass
        try:
            server.stop()  # (its process is gone: forgets the instance and its atexit call has nothing to do)
        except Exception:
            pass


def quiet_teardown() -> None:
    """What the interpreter's teardown still logs (an aiohttp session of s3fs collected unclosed, a
    handler whose stream was closed meanwhile) prints no ``--- Logging error ---`` traceback, and
    asyncio's "Unclosed client session" lines stay off the console."""
    logging.raiseExceptions = False
    quiet_unclosed()


def quiet_unclosed() -> None:
    """asyncio's "Unclosed client session" / "Unclosed connector" lines (an s3fs client dropped without
    closing its aiohttp session: nothing is lost) stay off the console."""
    asyncio_logger = logging.getLogger("asyncio")
    if not any(isinstance(f, _NoUnclosed) for f in asyncio_logger.filters):
        asyncio_logger.addFilter(_NoUnclosed())


class _NoUnclosed(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        try:
            msg = record.getMessage()
        except Exception:
            return True
        return not msg.startswith(("Unclosed client session", "Unclosed connector"))


def shutdown() -> None:
    """End a command in order: clients drained while the server is up, the server stopped, then a
    quiet teardown."""
    drain_clients()
    stop_servers()
    quiet_teardown()
