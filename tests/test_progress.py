"""Progress a person can follow: the sampler's progress callback (per denoising step, per guidance
iteration), the window bar's ETA after the first step, and what `depthsync run` prints by
default, with --quiet and with --verbose."""
from __future__ import annotations

import io
import json
import re
import subprocess
import sys

import pytest

import torch
from conftest import SMALL, parse_python, run_cli
from test_guidance import AffineDriftModel, drifting_video

from depthsync_flows import progress
from depthsync_tasks.method.presets import presets
from depthsync_tasks.method.sampler import denoise_window
from depthsync_tasks.method.windows import WindowInputs


def test_sampler_calls_progress_per_step_and_guidance_iteration():
    cfg = presets()["paper"].override({"scale.lr_mode": "contraction", "geometry.iters": 3})
    model = AffineDriftModel()
    rgb = drifting_video(12)
    first = denoise_window(model, WindowInputs(rgb[:8], seed=0), cfg)
    events = []
    second = denoise_window(model, WindowInputs(rgb[4:], overlap=4, seed=1), cfg, first, progress=events.append)
    plain = denoise_window(model, WindowInputs(rgb[4:], overlap=4, seed=1), cfg, first)
    assert torch.equal(second.latents, plain.latents)  # the callback observes, it changes nothing
    stages = [(e["stage"], e["step"]) for e in events]
    assert [s for st, s in stages if st == "step_done"] == [1, 2, 3, 4, 5]
    assert [s for st, s in stages if st == "denoiser"] == [1, 2, 3, 4, 5]
    geo = [(e["step"], e["iter"], e["iters"]) for e in events if e["stage"] == "geometry"]
    assert geo == [(4, 1, 3), (4, 2, 3), (4, 3, 3), (5, 1, 3), (5, 2, 3), (5, 3, 3)]  # the last two steps
    assert [s for st, s in stages if st == "scale"] == [4, 5]
    assert events[-1]["stage"] == "done" and set(events[-1]["timing"]) >= {"denoiser", "total"}
    assert all(e["num_steps"] == 5 for e in events)
    elapsed = [e["elapsed"] for e in events]
    assert elapsed == sorted(elapsed)
    # geometry iterations come between the step's clean prediction and its end
    i_den4, i_done4 = stages.index(("denoiser", 4)), stages.index(("step_done", 4))
    assert all(i_den4 < i < i_done4 for i, e in enumerate(events) if e["stage"] == "geometry" and e["step"] == 4)


def test_sampler_imports_neither_tqdm_nor_prefect():
    import ast

    import depthsync_tasks.method.sampler as sampler

    tree = parse_python(sampler.__file__)
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not names & {"tqdm", "prefect", "rich", "logging"}, names
    # (torch.hub imports tqdm itself, so sys.modules can only speak for prefect)
    code = "import sys, depthsync_tasks.method.sampler; print('prefect' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr[-2000:]


def test_window_bar_shows_an_eta_after_the_first_denoising_step():
    stream = io.StringIO()  # not a terminal: each refresh is one timestamped line
    bar = progress.WindowBar(3, 5, "room", stream=stream)
    bar.start_window(0, (0, 12))
    assert "ETA after the first denoising step" in stream.getvalue().splitlines()[-1]
    bar.event({"stage": "denoiser", "step": 1, "num_steps": 5, "elapsed": 0.1})
    bar.event({"stage": "step_done", "step": 1, "num_steps": 5, "elapsed": 2.0, "seconds": 2.0})
    last = stream.getvalue().splitlines()[-1]
    m = re.search(r"ETA (\d+\.\d)s", last)
    assert m and "window 1/3 frames 0-12: step 1/5 done" in last, last
    # 5 steps of 2 s per window: about 8 s left in this window and 10 s in each of the next two
    assert 27.0 < float(m.group(1)) <= 28.0
    assert re.match(r"\d\d:\d\d:\d\d\.\d{3} \| PROGRESS \| room windows:", last)
    bar.end_window(0, {"denoiser": 1.5, "geometry_guidance": 0.5, "total": 2.2}, cached=False)
    last = stream.getvalue().splitlines()[-1]
    assert "window 1/3 frames 0-12: done" in last and "last window 2.2s: denoiser 1.5s" in last
    bar.close()


def test_window_callback_without_a_bar_logs_at_most_every_few_seconds(monkeypatch):
    lines = []
    monkeypatch.setattr(progress, "LOG_EVERY", 0.0)
    cb = progress.window_callback(2, lines.append)
    cb({"stage": "geometry", "step": 4, "num_steps": 5, "iter": 7, "iters": 80, "elapsed": 3.0})
    assert lines == ["window 2: step 4/5 geometry iter 7/80, 3.0s into the window"]
    monkeypatch.setattr(progress, "LOG_EVERY", 3600.0)
    cb = progress.window_callback(2, lines.append)
    for _ in range(5):
        cb({"stage": "denoiser", "step": 1, "num_steps": 5, "elapsed": 0.1})
    assert len(lines) == 1
    progress.configure("off")
    try:
        assert progress.window_callback(0, lines.append) is None
    finally:
        progress.configure("log")


def _run_args(scene_folder, store):
    return ["run", str(scene_folder), "--store", str(store), "--resolution", f"{SMALL['height']}x{SMALL['width']}",
            "--window", str(SMALL["window"]), "--overlap", str(SMALL["overlap"]), "--preset", "baseline"]


@pytest.mark.slow
def test_run_prints_progress_by_default_nothing_with_quiet(scene_folder, tmp_path, cli_env):
    default = run_cli(_run_args(scene_folder, tmp_path / "a.zarr"), cli_env)
    assert default.returncode == 0, default.stderr[-3000:]
    err = default.stderr
    lines = [ln for ln in err.splitlines() if "| PROGRESS |" in ln]
    # the ETA appears after the first denoising step, before the first window is done
    first_eta = next(i for i, ln in enumerate(lines) if re.search(r"ETA \d", ln))
    assert "window 1/3 frames 0-12: step 1/5 done" in lines[first_eta]
    assert any("window 3/3 frames 16-24: step 5/5 done" in ln for ln in lines)
    for banner in ("Beginning flow run", "Finished in state", "Created flow run"):
        assert banner not in err, banner
    assert "progress: window 3/3" in err  # depthsync's own log lines stay
    assert "3 windows" in default.stdout and "stored depth is relative (1/disparity units" in default.stdout

    quiet = run_cli(_run_args(scene_folder, tmp_path / "b.zarr") + ["--quiet"], cli_env)
    assert quiet.returncode == 0, quiet.stderr[-3000:]
    assert quiet.stderr.strip() == "", quiet.stderr[-2000:]
    assert quiet.stdout.startswith("video room: 24 frames")

    verbose = run_cli(_run_args(scene_folder, tmp_path / "b.zarr") + ["--verbose", "--always-flow", "--json"],
                      cli_env)
    assert verbose.returncode == 0, verbose.stderr[-3000:]
    assert "Beginning flow run" in verbose.stderr and "Finished in state" in verbose.stderr
    assert json.loads(verbose.stdout)["computed"] == []


def test_quiet_and_verbose_together_is_a_usage_error(scene_folder, tmp_path, cli_env):
    out = run_cli(_run_args(scene_folder, tmp_path / "c.zarr") + ["--quiet", "--verbose"], cli_env)
    assert out.returncode == 2 and out.stderr.strip().splitlines() == [
        "depthsync: error: --quiet and --verbose: expected at most one of them"]
