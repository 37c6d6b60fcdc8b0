"""`depthsync demo` twice on one store: the first run computes everything, the second none.

    python -m benchmarks.demo_cache [--out DIR] [--always-flow] [-- extra demo arguments]

Prints both wall-clock times (each a fresh `depthsync demo` process, so imports and start-up are
counted) and their ratio, and checks from the second run's JSON that it computed no task. With
``--always-flow`` the second run goes through a Prefect flow (with its temporary server when
``PREFECT_API_URL`` is unset) instead of being answered from the store.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run_demo(args: list[str]) -> tuple[float, dict]:
    exe = Path(sys.executable).parent / "depthsync"
    t0 = time.perf_counter()
    p = subprocess.run([str(exe), "demo", *args, "--json"], capture_output=True, text=True, stdin=subprocess.DEVNULL)
    seconds = time.perf_counter() - t0
    if p.returncode != 0:
        sys.exit(f"demo failed (exit {p.returncode}):\n{p.stderr[-4000:]}")
    return seconds, json.loads(p.stdout)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="demo folder (default: a fresh temporary folder)")
    ap.add_argument("--always-flow", action="store_true", help="second run through a Prefect flow")
    ap.add_argument("extra", nargs="*", help="more `depthsync demo` arguments (after --)")
    a = ap.parse_args()
    out = a.out or tempfile.mkdtemp(prefix="depthsync-demo-bench-")
    if os.path.exists(out):
        shutil.rmtree(out)
    args = ["--out", out, *a.extra]
    first_s, first = run_demo(args)
    second_s, second = run_demo(args + (["--always-flow"] if a.always_flow else []))
    print(f"command: depthsync demo {' '.join(args)} --json")
    print(f"first run : {first_s:7.1f} s  ({len(first['computed'])} tasks computed, {first['frames']} frames, "
          f"{first['windows']} windows at {first['resolution'][0]}x{first['resolution'][1]})")
    print(f"second run: {second_s:7.1f} s  ({len(second['computed'])} tasks computed, {len(second['cached'])} cached"
          f"{', answered from the store' if second.get('answered_from_store') else ', through a Prefect flow'})")
    print(f"speed-up  : {first_s / second_s:5.1f}x")
    ok = not second["computed"] and first_s >= 4 * second_s
    print("OK" if ok else "NOT OK: the second run recomputed something or was less than 4x faster")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
