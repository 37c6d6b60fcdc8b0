"""``depthsync run --follow PIPE --copy-to FILE`` (issue 41): a named pipe that a live encoder writes an mkv into
is copied into ``FILE``'s partial name while that copy is followed; when the pipe ends the copy is renamed
``FILE`` and the result equals a one-shot run of it; SIGTERM keeps the partial copy, and the same command run
again finishes from it without reading the pipe. Wrong arguments end in one line, exit status 2."""
from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import BIN, complete_windows, run_cli, sigterm_once
from depthsync_flows import follow as F
from depthsync_flows.video import run_video
from depthsync_storage import DepthStore

from follow_helpers import FRAMES, OVERLAP, WINDOW
from follow_helpers import follow_settings as _settings
from follow_helpers import stitched_arrays as _stitched


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    from depthsync_tasks.inputs.synthetic import render_scene

    return np.asarray(render_scene(seed=5, num_frames=FRAMES, height=64, width=64).rgb, np.uint8)


class PipeWriter(threading.Thread):
    """Writes ``frames`` into the named pipe ``pipe`` as ``ffmpeg ... -f matroska PIPE`` does from a live source:
    x264 without look-ahead, a cluster every 100 ms, one frame every ``interval`` seconds (with ``hold``: after
    that many frames it waits for ``release``); a reader that goes away (a broken pipe) ends it, noted in
    ``broken``."""

    def __init__(self, pipe: Path, frames: np.ndarray, interval: float, hold: int | None = None):
        super().__init__(daemon=True)
        self.pipe, self.frames, self.interval, self.hold = pipe, frames, interval, hold
        self.broken, self.release = "", threading.Event()

    def run(self) -> None:
        from fractions import Fraction

        import av

        try:
            # opened here (the wait for the reader releases the GIL; PyAV's own open of a pipe would hold it, and the
            # reader, a thread of this process, could never come)
            sink = open(self.pipe, "wb", buffering=0)
            c = av.open(sink, mode="w", format="matroska", options={"flush_packets": "1", "cluster_time_limit": "100"})
            s = c.add_stream("libx264", rate=Fraction(10))
            s.options, s.pix_fmt = {"tune": "zerolatency"}, "yuv420p"
            s.width = s.height = 64
            for i, f in enumerate(self.frames):
                if i == self.hold:
                    self.release.wait(120)
                for p in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                    c.mux(p)
                time.sleep(self.interval)
            for p in s.encode():
                c.mux(p)
            c.close()
            sink.close()
        except Exception as exc:  # the reader went away (SIGTERM): av's error for EPIPE
            self.broken = str(exc) or type(exc).__name__


def test_a_pipe_copied_and_followed_ends_with_the_one_shot_result(frames, tmp_path):
    pipe, copy, store = tmp_path / "cam", tmp_path / "capture.mkv", tmp_path / "p.zarr"
    os.mkfifo(pipe)
    writer = PipeWriter(pipe, frames, interval=0.15)
    writer.start()
    seen_partial = []

    def on_step(st, r):
        seen_partial.append(os.path.exists(F.partial_name(str(copy))))

    got = F.follow_pipe(str(pipe), str(copy), _settings(store), on_step=on_step)
    writer.join(timeout=60)
    assert not writer.broken, writer.broken
    assert got.ended_by == "the end of the pipe" and got.steps[-1].last
    assert got.result["frames"] == FRAMES and got.result["video"] == "capture"
    assert copy.is_file() and not os.path.exists(F.partial_name(str(copy)))
    assert len(got.steps) >= 2 and all(st.frames in (8, 14, 20, 26) for st in got.steps[:-1])
    assert all(seen_partial[:-1]) and not seen_partial[-1]  # the copy under its partial name until the pipe ended
    assert sum(st.computed_windows for st in got.steps) == 5  # every window once
    again = run_video(str(copy), _settings(store), plain=True)  # the finished copy: all of it in the store
    assert again["video"] == "capture" and again["computed"] == [], again["computed"]
    one = run_video(str(copy), _settings(tmp_path / "one.zarr"), plain=True)
    a, b = _stitched(store, got.result), _stitched(tmp_path / "one.zarr", one)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_a_pipe_that_ends_before_any_byte_is_one_line_and_no_copy(tmp_path, capsys):
    from depthsync_flows import cli

    pipe, copy = tmp_path / "cam", tmp_path / "capture.mkv"
    os.mkfifo(pipe)
    closer = threading.Thread(target=lambda: os.close(os.open(pipe, os.O_WRONLY)), daemon=True)
    closer.start()
    assert cli.main(["run", str(pipe), "--store", str(tmp_path / "s.zarr"), "--follow", "--copy-to", str(copy)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("depthsync: error:") and "the pipe ended before any byte came" in err[-1], err
    assert "Traceback" not in "\n".join(err)
    assert not copy.exists() and not os.path.exists(F.partial_name(str(copy)))


@pytest.mark.parametrize("make, argv, says", [
    ("pipe", [], "add --copy-to FILE.mkv"),
    ("file", ["--copy-to", "{tmp}/c.mkv"], "--copy-to copies a named pipe into a file; expected a named pipe"),
    ("pipe", ["--copy-to", "{tmp}/c.avi"], "--copy-to {tmp}/c.avi: expected a file name ending .mp4"),
    ("pipe", ["--copy-to", "{tmp}/taken.mkv"], "the file exists"),
    ("pipe", ["--copy-to", "{tmp}/nowhere/c.mkv"], "does not exist"),
    ("pipe", ["--copy-to", "{tmp}/c.mkv", "--follow-marker", "DONE"], "--follow-marker with --copy-to"),
    ("pipe-no-follow", ["--copy-to", "{tmp}/c.mkv"], "expected with --follow PIPE"),
])
def test_wrong_pipe_arguments_are_one_line(tmp_path, capsys, make, argv, says):
    from depthsync_flows import cli

    target = tmp_path / ("cam" if make.startswith("pipe") else "clip.mkv")
    if make.startswith("pipe"):
        os.mkfifo(target)
    else:
        target.write_bytes(b"")
    (tmp_path / "taken.mkv").write_bytes(b"x")
    follow = [] if make == "pipe-no-follow" else ["--follow"]
    args = [a.format(tmp=tmp_path) for a in argv]
    assert cli.main(["run", str(target), "--store", str(tmp_path / "s.zarr"), *follow, *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("depthsync: error:") and says.format(tmp=tmp_path) in err[0], err


ARGS = ["--model", "toy-svd", "--preset", "baseline", "--window", str(WINDOW), "--overlap", str(OVERLAP),
        "--resolution", "64x64", "--json"]


@pytest.mark.slow
def test_sigterm_keeps_the_copy_and_the_same_command_finishes_from_it(frames, tmp_path, cli_env):
    pipe, copy, store = tmp_path / "cam", tmp_path / "capture.mkv", str(tmp_path / "term.zarr")
    os.mkfifo(pipe)
    writer = PipeWriter(pipe, frames, interval=0.05, hold=22)  # 14 frames past the margin: 2 whole windows
    writer.start()
    cmd = [str(BIN / "depthsync"), "run", str(pipe), "--store", store, "--follow", "--copy-to", str(copy), *ARGS]
    windows = lambda: complete_windows(lambda: DepthStore.open(store, mode="r"))  # noqa: E731
    finished, out, err, rc = sigterm_once(cmd, cli_env, windows, lambda found: len(found) >= 2)
    writer.release.set()
    writer.join(timeout=60)
    assert len(finished or []) >= 2 and rc == 130, err[-3000:]
    assert "Traceback" not in err
    partial = Path(F.partial_name(str(copy)))
    assert partial.is_file() and partial.stat().st_size > 0 and not copy.exists()
    kept = complete_windows(lambda: DepthStore.open(store, mode="r"))
    assert len(kept) >= len(finished)
    # the same command: the pipe has no writer now, and it is not read; the copy's frames are run
    resumed = run_cli(["run", str(pipe), "--store", store, "--follow", "--copy-to", str(copy), *ARGS], cli_env)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "the copy a stopped run left" in resumed.stderr
    r = json.loads(resumed.stdout)
    assert copy.is_file() and not partial.exists() and r["video"] == "capture"
    assert r["follow"]["ended_by"] == "the copy of a stopped run"
    computed = sum(run["computed_windows"] for run in r["follow"]["runs"])
    assert computed == r["windows"] - len(kept), (computed, r["windows"], len(kept))  # the stopped run's windows kept
    one = run_video(str(copy), _settings(tmp_path / "one.zarr"), plain=True)
    a, b = _stitched(store, r), _stitched(tmp_path / "one.zarr", one)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
