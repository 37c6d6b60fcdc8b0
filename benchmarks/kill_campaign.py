"""Campaigns against the store's promise: kill it anywhere, resume, and nothing claims data it does not hold.

Two parts, each a number of random trials of the real ``depthsync run`` command on a small synthetic scene
(16 frames at 64x64, windows of 6 with overlap 2: 4 windows, preset ``lite``), against an uninterrupted run
of the same settings on a local folder (the reference):

``kill``  (a local folder) each trial SIGKILLs the run's process group at a random moment, up to ``--kills``
          times in a row (uniform in 0 to 1.1 times the reference run's wall time), then resumes it to the
          end. After every kill the store is verified as ``depthsync status --verify`` does (every complete
          record's chunks read back against its checksums); at the end the stitched depth and disparity
          must equal the reference bit for bit and the stored metrics must be the same numbers.
``lease`` (an ``s3://`` store on moto's S3 server on 127.0.0.1, leases of ``DEPTHSYNC_LEASE_SECONDS=2``)
          each trial starts writer A, stops its whole process group with SIGSTOP at a random moment once A
          holds the video's lease (its lease stalls: no renewal, no write) for a random 0.5-6 s, starts
          writer B of the same input at that moment, then lets A go on (SIGCONT). B waits for the lease,
          takes it over once A's has run out, and writes; A, when it wakes, must find it lost and publish
          nothing. Then the store is verified and its stitched result compared with the reference.

A store "claims data it does not hold" when a complete record fails verification, or when its finished
stitched result differs from the reference's. The campaign counts those (the target is 0), and says how
each trial went. Runs report to one ``prefect server`` the campaign starts on 127.0.0.1 (as a Prefect
deployment's runs do), so a trial does not wait for a temporary server of its own.

    python -m benchmarks.kill_campaign --parts kill,lease --trials 8 --out benchmarks/results/kill_campaign.json

Each trial is appended to ``<out>.trials.jsonl`` as it ends; a rerun with the same ``--out`` and ``--seed``
goes on after the trials recorded there.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
import uuid
from pathlib import Path
from typing import Any

BIN = Path(sys.executable).parent
ARGS = ["--window", "6", "--overlap", "2", "--resolution", "64x64", "--preset", "lite",
        "--set", "scale.lr_mode=contraction", "--json"]
#: frames of each part's scene: the lease part's writer A runs long enough for writer B to start and wait
FRAMES = {"kill": 16, "lease": 32}
LEASE_SECONDS = "2"
#: what a command's stderr must not hold (tracebacks; issue 40, finding 14)
NOISE = ("Traceback", "--- Logging error ---", "Exception during reset", "Error flushing", "Unclosed client session")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_prefect(home: Path, env: dict[str, str]) -> tuple[subprocess.Popen, str]:
    """A ``prefect server start`` on a free loopback port; (process, API URL)."""
    port = _free_port()
    home.mkdir(parents=True, exist_ok=True)
    log = open(home / "server.log", "w")
    proc = subprocess.Popen([str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
                            env={**env, "PREFECT_HOME": str(home)}, stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    url = f"http://127.0.0.1:{port}/api"
    deadline = time.time() + 240
    while time.time() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"kill_campaign: prefect server exited with {proc.returncode}; see {home}/server.log")
        try:
            with urllib.request.urlopen(url + "/health", timeout=2) as r:
                if r.status == 200:
                    return proc, url
        except Exception:
            time.sleep(0.5)
    proc.kill()
    raise SystemExit(f"kill_campaign: prefect server did not answer in 240 s; see {home}/server.log")


def start_moto() -> tuple[Any, dict[str, str]]:
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # (a line per request otherwise)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=_free_port(), verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    return server, {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                    "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": f"http://{host}:{port}"}


def depthsync(scene: Path, store: str, env: dict[str, str], quiet: bool = True) -> subprocess.Popen:
    """``depthsync run`` of ``scene`` (all its frames) into ``store``, in a process group of its own."""
    frames = str(len(list((scene / "rgb").iterdir())))
    return subprocess.Popen([str(BIN / "depthsync"), "run", str(scene), "--store", store, *ARGS, "--max-frames",
                             frames, *(["--quiet"] if quiet else [])], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True, start_new_session=True)


class Lines:
    """A process's stderr read as it comes, in a thread; ``seen`` is set at the first line holding ``text``."""

    def __init__(self, proc: subprocess.Popen, text: str):
        import threading

        self.lines: list[str] = []
        self.seen = threading.Event()
        self.thread = threading.Thread(target=self._read, args=(proc, text), daemon=True)
        self.thread.start()

    def _read(self, proc: subprocess.Popen, text: str) -> None:
        for line in proc.stderr:
            self.lines.append(line)
            if text in line:
                self.seen.set()

    def text(self) -> str:
        self.thread.join(timeout=60)
        return "".join(self.lines)


def finish(proc: subprocess.Popen, timeout: float = 900) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def _open(store: str):
    from depthsync_storage import DepthStore

    if store.startswith("s3://"):
        import s3fs

        s3fs.S3FileSystem.clear_instance_cache()  # as a new reader sees it
    return DepthStore.open(store, mode="r")


def verify(store: str) -> dict[str, int]:
    """Every complete record of every video read back against its checksums (``status --verify``)."""
    from depthsync_flows.cli.status import verify_video

    counts = {"ok": 0, "failed": 0, "unverifiable": 0}
    problems: list[str] = []
    try:
        s = _open(store)
        ids = s.video_ids()
    except Exception:  # killed before the store or its first group was written: nothing to claim
        return {**counts, "problems": []}
    for vid in ids:
        for row in verify_video(s, vid):
            counts[row["state"]] += 1
            if row["state"] == "failed":
                problems.append(f"{vid}: {row['path']}: {row['problems'][:2]}")
    return {**counts, "problems": problems}


def result_digest(store: str, result: dict[str, Any]) -> dict[str, Any]:
    """sha256 of the stitched depth and disparity, and the stored metrics, of a run's ``--json`` result."""
    import numpy as np

    v = _open(store).video(result["video"])
    out: dict[str, Any] = {"stitched": result["stitched"]}
    for name in ("depth", "disparity"):
        a = np.ascontiguousarray(v.read(f"{result['stitched']}/{name}"))
        out[name] = hashlib.sha256(a.tobytes()).hexdigest() + f":{a.dtype}:{list(a.shape)}"
    out["metrics"] = {k: v for k, v in sorted((result.get("metrics") or {}).items()) if isinstance(v, float)}
    return out


_FS: dict[str, Any] = {}


def lease_held(store: str) -> bool:
    """Whether a video's lease object is there (one client for the campaign, its listing cache dropped)."""
    import s3fs

    fs = _FS.get("fs")
    if fs is None:
        fs = _FS["fs"] = s3fs.S3FileSystem(skip_instance_cache=True)
    fs.invalidate_cache()
    prefix = store[len("s3://"):].rstrip("/") + ".locks"
    try:
        return any(p.endswith(".lock") and not p.endswith("claim.lock") for p in fs.find(prefix))
    except FileNotFoundError:
        return False


def last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1][:300] if lines else ""


# ---------------------------------------------------------------------- the trials
def kill_trial(rng: random.Random, scene: Path, work: Path, env: dict[str, str], ref: dict[str, Any],
               ref_seconds: float, kills: int) -> dict[str, Any]:
    store = str(work / f"kill-{uuid.uuid4().hex[:8]}.zarr")
    events = []
    for _ in range(kills):
        delay = rng.uniform(0.0, 1.1 * ref_seconds)
        proc = depthsync(scene, store, env)
        try:
            proc.wait(timeout=delay)
            rc, _, err = finish(proc)
            events.append({"delay_s": round(delay, 2), "killed": False, "rc": rc})
            if rc != 0:
                return {"store": store, "events": events, "error": last_line(err)}
            break  # finished before the kill
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            finish(proc)
            events.append({"delay_s": round(delay, 2), "killed": True, "verify": verify(store)})
    rc, out, err = finish(depthsync(scene, store, env))
    trial: dict[str, Any] = {"store": store, "events": events, "resume_rc": rc,
                             "noise": any(n in err for n in NOISE)}
    if rc != 0:
        trial["error"] = last_line(err)
        return trial
    res = json.loads(out)
    trial["resumed_cached"] = res["cached"].count("window")
    trial["verify"] = verify(store)
    trial["digest_equal"] = result_digest(store, res) == ref
    trial["claims_missing"] = (any(e.get("verify", {}).get("failed") for e in events)
                               or bool(trial["verify"]["failed"]))
    shutil.rmtree(store, ignore_errors=True)
    shutil.rmtree(store + ".locks", ignore_errors=True)
    return trial


def lease_trial(rng: random.Random, scene: Path, env: dict[str, str], ref: dict[str, Any]) -> dict[str, Any]:
    import s3fs

    bucket = f"campaign-{uuid.uuid4().hex[:8]}"
    s3fs.S3FileSystem(skip_instance_cache=True).mkdir(bucket)
    store = f"s3://{bucket}/s.zarr"
    a = depthsync(scene, store, env)
    deadline = time.time() + 300
    while not lease_held(store) and a.poll() is None and time.time() < deadline:
        time.sleep(0.1)
    b = depthsync(scene, store, env, quiet=False)  # its "waiting for process N" line says when it waits
    b_err = Lines(b, "waiting for process")
    t0 = time.time()
    while not b_err.seen.is_set() and a.poll() is None and b.poll() is None and time.time() - t0 < 300:
        time.sleep(0.05)
    trial: dict[str, Any] = {"store": store, "b_waited": b_err.seen.is_set(),
                             "b_wait_after_s": round(time.time() - t0, 2)}
    delay, stall = rng.uniform(0.0, 3.0), rng.uniform(0.5, 6.0)
    trial.update(stop_after_wait_s=round(delay, 2), stall_s=round(stall, 2))
    try:
        a.wait(timeout=delay)
        trial["a_finished_before_stall"] = True
    except subprocess.TimeoutExpired:
        trial["a_finished_before_stall"] = False
        os.killpg(a.pid, signal.SIGSTOP)  # A's lease stalls: no renewal, no write, its clock stands still
        time.sleep(stall)
        os.killpg(a.pid, signal.SIGCONT)
    rc_a, out_a, err_a = finish(a)
    rc_b = b.wait(timeout=900)
    out_b, err_b = b.stdout.read(), b_err.text()
    trial.update(a_rc=rc_a, b_rc=rc_b, a_last=last_line(err_a) if rc_a else "", b_last=last_line(err_b) if rc_b else "",
                 a_lost_lease="lost its lease" in err_a or "LeaseLost" in err_a,
                 noise=[w for w, (rc, err) in (("a", (rc_a, err_a)), ("b", (rc_b, err_b)))
                        if any(n in err for n in NOISE)])
    trial["verify"] = verify(store)
    digests = []
    for rc, out in ((rc_a, out_a), (rc_b, out_b)):
        if rc == 0:
            digests.append(result_digest(store, json.loads(out)) == ref)
    trial["finished_equal"] = digests
    trial["claims_missing"] = bool(trial["verify"]["failed"]) or not all(digests)
    if rc_b != 0:  # B must finish: it waits for the lease without a limit
        trial["error"] = f"writer B exit {rc_b}: {trial['b_last']}"
    return trial


# ---------------------------------------------------------------------- the campaign
def summary(part: str, trials: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {"trials": len(trials), "errors": sum(1 for t in trials if t.get("error")),
                           "frames": FRAMES[part],
                           "reference_seconds": sorted({t["reference_seconds"] for t in trials
                                                        if t.get("reference_seconds")}),
                           "commands_with_tracebacks": sum(1 for t in trials if t.get("noise")),
                           "stores_claiming_missing_data": sum(1 for t in trials if t.get("claims_missing"))}
    if part == "kill":
        kills = [e for t in trials for e in t["events"] if e["killed"]]
        out.update(kills=len(kills), bit_identical=sum(1 for t in trials if t.get("digest_equal")),
                   records_verified_after_kills=sum(e["verify"]["ok"] for e in kills),
                   windows_answered_on_resume=sum(t.get("resumed_cached", 0) for t in trials))
    else:
        stalled = [t for t in trials if not t.get("a_finished_before_stall")]
        out.update(stalled=len(stalled), b_waited=sum(1 for t in trials if t.get("b_waited")),
                   stalled_while_b_waited=sum(1 for t in stalled if t.get("b_waited")),
                   stalls_past_lease=sum(1 for t in stalled if t["stall_s"] > float(LEASE_SECONDS)),
                   a_failed=sum(1 for t in trials if t["a_rc"] != 0),
                   a_said_lost=sum(1 for t in trials if t["a_lost_lease"]),
                   b_finished=sum(1 for t in trials if t["b_rc"] == 0),
                   finished_results_equal=sum(sum(t["finished_equal"]) for t in trials),
                   finished_results=sum(len(t["finished_equal"]) for t in trials))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.kill_campaign", description=__doc__.split("\n")[0])
    ap.add_argument("--parts", default="kill,lease", help="kill, lease or both (default kill,lease)")
    ap.add_argument("--trials", type=int, default=8, help="kill trials (default 8)")
    ap.add_argument("--lease-trials", type=int, default=None, help="lease trials (default: --trials)")
    ap.add_argument("--kills", type=int, default=2, help="kills in a row per kill trial before the resume (default 2)")
    ap.add_argument("--seed", type=int, default=40)
    ap.add_argument("--out", default=None, help="JSON result (and <out>.trials.jsonl, the checkpoint)")
    ap.add_argument("--work", default=None, help="scratch folder (default a temporary one, removed after)")
    a = ap.parse_args(argv)
    import faulthandler

    faulthandler.register(signal.SIGUSR1)  # (kill -USR1 PID: where the campaign is)
    from depthsync_flows.cli import shutdown

    shutdown.quiet_unclosed()  # s3fs clients this process drops print "Unclosed client session" otherwise
    parts = [p.strip() for p in a.parts.split(",") if p.strip()]
    bad = [p for p in parts if p not in ("kill", "lease")]
    if bad or not parts or a.trials < 1 or a.kills < 1:
        print(f"kill_campaign: --parts {a.parts!r} --trials {a.trials} --kills {a.kills}: expected parts of kill, "
              "lease and positive counts", file=sys.stderr)
        return 2
    work = Path(a.work or tempfile.mkdtemp(prefix="kill-campaign-"))
    work.mkdir(parents=True, exist_ok=True)
    checkpoint = Path(a.out + ".trials.jsonl") if a.out else work / "trials.jsonl"
    done: dict[str, list[dict[str, Any]]] = {"kill": [], "lease": []}
    if checkpoint.exists():
        for line in checkpoint.read_text().splitlines():
            row = json.loads(line)
            if row.get("seed") == a.seed:
                done[row["part"]].append(row)
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1", "OMP_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", "PREFECT_UI_ENABLED": "false"}
    env.pop("PREFECT_API_URL", None)
    prefect, url = start_prefect(work / "prefect-home", env)
    env["PREFECT_API_URL"] = url
    moto = None
    try:
        from depthsync_tasks.inputs.synthetic import render_scene

        for part in parts:
            count = a.trials if part == "kill" else (a.lease_trials or a.trials)
            if len(done[part]) >= count:
                continue
            scene = work / f"room{FRAMES[part]}"
            if not scene.exists():
                render_scene(seed=1, num_frames=FRAMES[part], height=64, width=64).write_folder(scene)
            t0 = time.time()
            ref_store = str(work / f"reference{FRAMES[part]}.zarr")
            shutil.rmtree(ref_store, ignore_errors=True)
            rc, out, err = finish(depthsync(scene, ref_store, env))
            ref_seconds = time.time() - t0
            if rc != 0:
                print(f"kill_campaign: the reference run failed (exit {rc}): {last_line(err)}", file=sys.stderr)
                return 1
            ref = result_digest(ref_store, json.loads(out))
            print(f"{part}: reference run of {FRAMES[part]} frames {ref_seconds:.1f} s, stitched {ref['stitched']}",
                  flush=True)
            rng = random.Random(f"{a.seed}-{part}")
            penv = env
            if part == "lease":
                moto, aws = start_moto()
                penv = {**env, **aws, "DEPTHSYNC_LEASE_SECONDS": LEASE_SECONDS}
                os.environ.update(aws)
            count = a.trials if part == "kill" else (a.lease_trials or a.trials)
            for i in range(count):
                draws = rng.random()  # one draw per trial first: a resumed campaign repeats the same trials
                if i < len(done[part]):
                    continue
                trial_rng = random.Random(f"{a.seed}-{part}-{i}-{draws}")
                t = time.time()
                if part == "kill":
                    row = kill_trial(trial_rng, scene, work, penv, ref, ref_seconds, a.kills)
                else:
                    row = lease_trial(trial_rng, scene, penv, ref)
                row.update(part=part, trial=i, seed=a.seed, seconds=round(time.time() - t, 1),
                           frames=FRAMES[part], reference_seconds=round(ref_seconds, 1))
                done[part].append(row)
                with open(checkpoint, "a") as f:
                    f.write(json.dumps(row) + "\n")
                print(f"{part} trial {i + 1}/{count}: {json.dumps(row)}", flush=True)
            if moto is not None:
                moto.stop()
                moto = None
    finally:
        if moto is not None:
            moto.stop()
        os.killpg(prefect.pid, signal.SIGTERM)
        try:
            prefect.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(prefect.pid, signal.SIGKILL)
        if not a.work:
            shutil.rmtree(work, ignore_errors=True)
    result = {"command": "python -m benchmarks.kill_campaign " + " ".join(argv if argv is not None else sys.argv[1:]),
              "seed": a.seed, "load_average": list(os.getloadavg()),
              "parts": {p: summary(p, done[p]) for p in parts}}
    print(json.dumps(result["parts"], indent=2))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps({**result, "trials": {p: done[p] for p in parts}}, indent=1) + "\n")
    bad_stores = sum(s["stores_claiming_missing_data"] for s in result["parts"].values())
    return 1 if bad_stores else 0


if __name__ == "__main__":
    sys.exit(main())
