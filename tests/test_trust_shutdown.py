"""A run that worked shows no traceback: not from Prefect's temporary server or its clients shutting
down, and not from a logging handler left on a stream that has been closed since."""
from __future__ import annotations

import io
import logging
import os
import subprocess
import sys

import prefect  # noqa: F401  (Prefect configures logging on import: at collection, not inside a case)
import pytest
from conftest import BIN
from depthsync_flows import cli

#: what a shutdown that is not clean prints on stderr (each with a traceback)
SHUTDOWN_NOISE = ("Traceback", "--- Logging error ---", "Exception during reset", "Error flushing")
SMALL_RUN = ["--model", "toy-svd", "--resolution", "64x64", "--window", "12", "--overlap", "4",
             "--set", "scale.lr_mode=contraction"]


def _prefect_console_handlers() -> list[logging.StreamHandler]:
    from prefect.logging.configuration import ensure_logging_setup

    ensure_logging_setup()
    loggers = [logging.getLogger()] + [lg for name, lg in logging.Logger.manager.loggerDict.items()
                                       if isinstance(lg, logging.Logger) and name.startswith("prefect")]
    return [h for lg in loggers for h in lg.handlers
            if isinstance(h, logging.StreamHandler) and type(h).__module__.startswith("prefect")]


def test_a_command_logs_to_its_own_stderr_not_a_closed_one(monkeypatch, tmp_path):
    """Prefect's console handlers keep the stream they were set up with; once that stream is closed
    (a caller that captured an earlier command's stderr), every line printed a Logging error
    traceback. Each command points them at its own stderr."""
    handlers = _prefect_console_handlers()
    assert handlers, "Prefect has no console handler to test"
    earlier = io.StringIO()
    saved = [(h, h.stream, getattr(getattr(h, "console", None), "file", None)) for h in handlers]
    try:
        for h in handlers:  # as an earlier command left them: on its stderr, closed since
            h.stream = earlier
            if getattr(h, "console", None) is not None:
                h.console.file = earlier
        earlier.close()
        now = io.StringIO()
        monkeypatch.setattr(sys, "stderr", now)
        assert cli.main(["run", str(tmp_path / "missing.mp4")]) == 2
        logging.getLogger("prefect.flow_runs").error("a line after the command", extra={
            "flow_run_name": "f", "flow_run_id": "0", "send_to_api": False})  # (no run: not for the API)
        text = now.getvalue()
    finally:
        for h, stream, file in saved:
            h.stream = stream
            if file is not None:
                h.console.file = file
    assert "--- Logging error ---" not in text and "Traceback" not in text, text
    assert "a line after the command" in text


#: imported by every Python process of a command (``PYTHONPATH``); in Prefect's temporary server only
#: (its environment has ``PREFECT__SERVER_EPHEMERAL=1``) it prints, as it starts and as it exits, what the
#: server printed on shutdown in the runs that showed finding 14 (and, after its shutdown, as uvicorn
#: re-raises the SIGTERM it was stopped with). That server's output is the same in any
#: run, so a command that lets it reach the user's stderr fails every time, not one run in several.
NOISY_SERVER = """
import os
if os.environ.get("PREFECT__SERVER_EPHEMERAL") == "1":
    import signal
    import sys

    def _say(when):
        sys.stderr.write("Traceback (most recent call last):\\n  File \\"pool/base.py\\", line 986, in _finalize\\n"
                         f"sqlalchemy.pool.impl.AsyncAdaptedQueuePool Exception during reset ({when})\\n"
                         f"prefect.server.services.task_run_recorder - Error flushing 1 events ({when})\\n")
        sys.stderr.flush()

    def _on_term(signum, frame):  # uvicorn restores this handler after its shutdown and raises SIGTERM again
        _say("server exit")
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGTERM)

    _say("server start")
    signal.signal(signal.SIGTERM, _on_term)
"""


def _depthsync(*args: str, env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "depthsync"), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)


def _clean(p: subprocess.Popen, what: str) -> str:
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, f"{what}: exit {p.returncode}\n{err[-3000:]}"
    noise = [s for s in SHUTDOWN_NOISE if s in err]
    assert not noise, f"{what}: {noise} on stderr after a successful run\n{err[-4000:]}"
    return err


@pytest.mark.slow
def test_successful_runs_end_without_tracebacks(tmp_path, scene_folder):
    """Through Prefect's temporary server (no ``PREFECT_API_URL``), as a user runs it: a first run, a
    collection rerun on its finished store (``--always-flow``: through the server), and two runs of one
    input at once (one waits for the other), each with a server that prints tracebacks as it starts and
    stops (:data:`NOISY_SERVER`). None reaches the command's stderr; the server's log file has them."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(NOISY_SERVER)
    log = tmp_path / "server.log"
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(PYTHONPATH=os.pathsep.join(p for p in (str(site), env.get("PYTHONPATH")) if p),
               DEPTHSYNC_SERVER_LOG=str(log), PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="180")  # (busy box)
    store = str(tmp_path / "s.zarr")
    _clean(_depthsync("run", str(scene_folder), *SMALL_RUN, "--store", store, env=env), "first run")
    _clean(_depthsync("collection", str(scene_folder), *SMALL_RUN, "--store", store, "--always-flow", env=env),
           "collection rerun on its finished store")
    other = str(tmp_path / "o.zarr")
    both = [_depthsync("run", str(scene_folder), *SMALL_RUN, "--store", other, env=env) for _ in range(2)]
    for i, p in enumerate(both):
        _clean(p, f"overlapping run {i + 1}")
    text = log.read_text()
    # a server per command that reached Prefect: the first run, the collection, each overlapping run that ran
    # a flow (the one that waited answers from the store without one)
    assert text.count("Exception during reset (server start)") >= 3, text[-3000:]
    assert "Error flushing 1 events (server exit)" in text, text[-3000:]  # (a server stopped with SIGTERM)


#: a process whose Prefect console handlers write to a stream closed since (pytest's capture at the end of
#: a suite), that leaves an aiohttp session unclosed (as s3fs's clients are) for the interpreter's teardown
_UNCLOSED = """
import asyncio, io, logging, sys
import aiohttp
from prefect.logging.configuration import ensure_logging_setup
ensure_logging_setup()
closed = io.StringIO()
for h in logging.getLogger().handlers:
    if isinstance(h, logging.StreamHandler):
        h.stream = closed
closed.close()
KEEP = []
async def make():
    KEEP.append(aiohttp.ClientSession())
loop = asyncio.new_event_loop()
loop.run_until_complete(make())
KEEP.append(loop)
if sys.argv[1] == "quiet":
    from depthsync_flows.cli import shutdown
    shutdown.quiet_teardown()
"""


@pytest.mark.parametrize("teardown", ["as before", "quiet"])
def test_the_teardown_prints_no_logging_error(teardown):
    """What ``tests/conftest.py`` (``pytest_unconfigure``) and the command line do at the end:
    :func:`shutdown.quiet_teardown`. Without it the case shows the suite's ``--- Logging error ---``."""
    p = subprocess.run([sys.executable, "-c", _UNCLOSED, teardown], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    if teardown == "quiet":
        assert "--- Logging error ---" not in p.stderr and "Traceback" not in p.stderr, p.stderr[-3000:]
    else:  # the case reproduces what the suite printed
        assert "--- Logging error ---" in p.stderr and "Unclosed client session" in p.stderr, p.stderr[-3000:]
