"""``--runner dask+tls://HOST:PORT``: a collection on a Dask scheduler that speaks TLS and admits only
clients with a certificate (issue 40, finding 13: ``dask://`` is plain TCP, unauthenticated). The client's
certificates come from Dask's own configuration (``DASK_DISTRIBUTED__COMM__TLS__*``); without them the
command stops with one line before anything runs."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import time

import pytest
from conftest import BIN, run_cli

QUICK = ["--window", "8", "--overlap", "2", "--resolution", "64x64", "--max-frames", "16", "--preset", "lite",
         "--set", "scale.lr_mode=contraction", "--json"]
TLS_ENV = ("DASK_DISTRIBUTED__COMM__TLS__CA_FILE", "DASK_DISTRIBUTED__COMM__TLS__CLIENT__CERT",
           "DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY")


def test_a_tls_runner_without_certificates_is_one_line_exit_2(tmp_path, scene_folder, capsys, monkeypatch):
    from depthsync_flows import cli

    for name in TLS_ENV:
        monkeypatch.delenv(name, raising=False)
    rc = cli.main(["collection", str(scene_folder), "--store", str(tmp_path / "s.zarr"), "--runner",
                   "dask+tls://127.0.0.1:9"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("depthsync: error: --runner dask+tls://127.0.0.1:9: a TLS scheduler needs ")
    assert all(name in err[0] for name in TLS_ENV), err[0]
    monkeypatch.setenv(TLS_ENV[0], str(tmp_path / "missing-ca.pem"))
    monkeypatch.setenv(TLS_ENV[1], str(tmp_path / "missing-ca.pem"))
    monkeypatch.setenv(TLS_ENV[2], str(tmp_path / "missing-ca.pem"))
    rc = cli.main(["collection", str(scene_folder), "--store", str(tmp_path / "s.zarr"), "--runner",
                   "dask+tls://127.0.0.1:9"])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2 and len(err) == 1 and "missing-ca.pem" in err[0] and "no such readable file" in err[0], err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _certificate(folder) -> tuple[str, str]:
    """A self-signed certificate for 127.0.0.1 (its own CA) and its key."""
    cert, key = str(folder / "cert.pem"), str(folder / "key.pem")
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", cert,
                    "-days", "2", "-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost"],
                   check=True, capture_output=True, timeout=60)
    return cert, key


@pytest.mark.slow
def test_a_collection_on_a_tls_scheduler(tmp_path, scene_folder, cli_env):
    cert, key = _certificate(tmp_path)
    tls = ["--tls-ca-file", cert, "--tls-cert", cert, "--tls-key", key]
    port = _free_port()
    env = {**cli_env, "DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION": "True",
           "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "20", "DEPTHSYNC_WORKER_THREADS": "1"}
    procs = []
    log = open(tmp_path / "cluster.log", "w")
    try:
        procs.append(subprocess.Popen([str(BIN / "dask"), "scheduler", "--protocol", "tls", "--host", "127.0.0.1",
                                       "--port", str(port), "--no-dashboard", *tls], env=env, stdout=log,
                                      stderr=subprocess.STDOUT))
        address = f"127.0.0.1:{port}"
        procs.append(subprocess.Popen([str(BIN / "dask"), "worker", f"tls://{address}", "--nthreads", "1",
                                       "--no-dashboard", *tls], env=env, stdout=log, stderr=subprocess.STDOUT))
        client_env = {**env, TLS_ENV[0]: cert, TLS_ENV[1]: cert, TLS_ENV[2]: key}
        # the scheduler answers a client with the certificate, and has its worker
        probe = ("import sys, time\nfrom distributed import Client\n"
                 f"c = Client('tls://{address}', timeout=60)\n"
                 "t = time.time()\nwhile not c.scheduler_info()['workers'] and time.time() - t < 120: time.sleep(0.5)\n"
                 "print(len(c.scheduler_info()['workers']))")
        deadline = time.time() + 180
        while True:
            p = subprocess.run([str(BIN / "python"), "-c", probe], env=client_env, capture_output=True, text=True,
                               timeout=200)
            if p.returncode == 0 and p.stdout.strip() == "1":
                break
            assert time.time() < deadline, (p.stderr[-2000:], (tmp_path / "cluster.log").read_text()[-3000:])
            time.sleep(2)
        store = str(tmp_path / "s.zarr")
        r = run_cli(["collection", str(scene_folder), "--store", store, "--runner", f"dask+tls://{address}", *QUICK],
                    client_env, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        rows = json.loads(r.stdout)
        assert [row["status"] for row in rows] == ["completed"], rows
        assert rows[0]["worker"]["address"].startswith("tls://127.0.0.1:"), rows[0]["worker"]
        assert rows[0]["worker"]["pid"] != os.getpid()
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()
