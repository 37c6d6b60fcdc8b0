"""``depthsync run --follow`` (issue 41, part 2): a folder that a writer fills frame by frame is processed
as it grows, every window once, and following ends by itself with the one-shot result; SIGTERM while
following leaves a store that a plain rerun resumes."""
from __future__ import annotations

import json
import os
import shutil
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
def full_scene(tmp_path_factory) -> Path:
    from depthsync_tasks.inputs.synthetic import render_scene

    path = tmp_path_factory.mktemp("follow") / "full"
    render_scene(seed=5, num_frames=FRAMES, height=64, width=64).write_folder(path)
    (path / "poses.txt").unlink()  # a capture that writes colour and depth
    return path


class Writer(threading.Thread):
    """Copies ``full``'s frames into ``folder`` one by one, each file written under a temporary name and
    renamed (colour first, then depth: the reader sees them out of step in between)."""

    def __init__(self, full: Path, folder: Path, interval: float):
        super().__init__(daemon=True)
        self.full, self.folder, self.interval = full, folder, interval
        self.written: list[float] = []
        for sub in ("rgb", "depth"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        for name in ("intrinsics.txt", "meta.json"):
            shutil.copy2(full / name, folder / name)

    def run(self) -> None:
        for f in sorted((self.full / "rgb").iterdir()):
            for sub in ("rgb", "depth"):
                tmp = self.folder / sub / f".{f.name}.part"
                shutil.copyfile(self.full / sub / f.name, tmp)
                os.replace(tmp, self.folder / sub / f.name)
                time.sleep(self.interval / 4)
            self.written.append(time.monotonic())
            time.sleep(self.interval / 2)


def test_whole_windows_end_plans_only_whole_windows():
    from depthsync_tasks.method.windows import plan_windows

    for n in range(1, 60):
        end = F.whole_windows_end(n, WINDOW, OVERLAP)
        assert end <= n and (end == 0) == (n < WINDOW)
        if end:
            assert all(b - a == WINDOW for a, b in plan_windows(end, WINDOW, OVERLAP))
            assert F.whole_windows_end(end + WINDOW - OVERLAP - 1, WINDOW, OVERLAP) == end


def test_follow_ends_by_itself_with_the_one_shot_result(full_scene, tmp_path):
    folder, store = tmp_path / "capture", tmp_path / "follow.zarr"
    writer = Writer(full_scene, folder, interval=0.2)
    steps = []
    writer.start()
    got = F.follow(str(folder), _settings(store), idle=3.0, on_step=lambda st, r: steps.append(st))
    writer.join(timeout=60)
    assert "no new frame for 3s" in got.ended_by
    assert got.result["frames"] == FRAMES and got.steps[-1].last
    assert len(got.steps) >= 2  # at least one run while the writer was writing
    assert all(st.frames in (8, 14, 20, 26) for st in got.steps[:-1])  # whole windows only
    assert sum(st.computed_windows for st in got.steps) == 5  # every window once
    one = run_video(str(full_scene), _settings(tmp_path / "one.zarr"), plain=True)
    a, b = _stitched(store, got.result), _stitched(tmp_path / "one.zarr", one)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_follow_ends_on_the_marker(full_scene, tmp_path):
    folder = tmp_path / "capture"
    shutil.copytree(full_scene, folder)
    (folder / "DONE").write_text("")
    got = F.follow(str(folder), _settings(tmp_path / "m.zarr"), idle=600, marker="DONE")
    assert got.ended_by.startswith("the marker") and got.result["frames"] == FRAMES
    assert [st.last for st in got.steps] == [True]


ARGS = ["--model", "toy-svd", "--preset", "baseline", "--window", str(WINDOW), "--overlap", str(OVERLAP),
        "--resolution", "64x64", "--json"]


@pytest.mark.slow
def test_sigterm_while_following_leaves_a_store_that_resumes(full_scene, tmp_path, cli_env):
    folder, store = tmp_path / "capture", str(tmp_path / "term.zarr")
    writer = Writer(full_scene, folder, interval=0.05)
    writer.start()
    cmd = [str(BIN / "depthsync"), "run", str(folder), "--store", store, "--follow", "--follow-idle", "60", *ARGS]
    windows = lambda: complete_windows(lambda: DepthStore.open(store, mode="r"))  # noqa: E731
    finished, out, err, rc = sigterm_once(cmd, cli_env, windows, lambda found: len(found) >= 2)
    writer.join(timeout=60)
    assert len(finished or []) >= 2, err[-3000:]
    assert rc == 130, err[-3000:]
    assert "Traceback" not in err
    kept = complete_windows(lambda: DepthStore.open(store, mode="r"))
    assert len(kept) >= len(finished)
    resumed = run_cli(["run", str(folder), "--store", store, *ARGS], cli_env)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    r = json.loads(resumed.stdout)
    assert r["cached"].count("window") == len(kept) and r["computed"].count("window") == 5 - len(kept)
    one_store = str(tmp_path / "one.zarr")
    one = run_cli(["run", str(full_scene), "--store", one_store, *ARGS], cli_env)
    assert one.returncode == 0, one.stderr[-3000:]
    o = json.loads(one.stdout)
    a, b = _stitched(store, r), _stitched(one_store, o)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


class VideoWriter(threading.Thread):
    """Writes ``full``'s colour frames into a fragmented mp4 at ``path``, one frame every ``interval`` seconds
    (``visualize.VideoWriter(live=True)``: each frame reaches the file as it is encoded)."""

    def __init__(self, full: Path, path: Path, interval: float, codec: str = "libx264"):
        super().__init__(daemon=True)
        self.full, self.path, self.interval, self.codec = full, path, interval, codec

    def run(self) -> None:
        import cv2
        from depthsync_tasks.outputs.visualize import VideoWriter as Mp4Writer

        out = (Mp4Writer(self.path, 10.0, live=True) if self.path.suffix == ".mp4"
               else Mkv(self.path, self.codec) if self.path.suffix == ".webm" else Mkv(self.path))
        try:
            for f in sorted((self.full / "rgb").iterdir()):
                out.write(cv2.imread(str(f))[None, ..., ::-1])
                time.sleep(self.interval)
        finally:
            out.close()


#: a live encoder's options: no look-ahead (x264), or VP8/VP9 in real time without lagged (alt-ref) frames
LIVE_OPTIONS = {"libx264": {"tune": "zerolatency"},
                "libvpx": {"deadline": "realtime", "lag-in-frames": "0", "cpu-used": "8"},
                "libvpx-vp9": {"deadline": "realtime", "lag-in-frames": "0", "cpu-used": "8"}}


def encoder_missing(codec: str) -> str | None:
    """Why this PyAV cannot encode ``codec`` (its wheel was built without it), or None."""
    import av

    try:
        av.codec.Codec(codec, "w")
    except Exception as exc:  # av.codec.codec.UnknownCodecError, or an older PyAV's ValueError
        return f"this PyAV ({av.__version__}) has no {codec} encoder: {exc}"
    return None


class Mkv:
    """A Matroska file (mkv; webm for VP8/VP9) written as a live encoder writes it: ``codec`` without look-ahead
    (:data:`LIVE_OPTIONS`), a cluster every 100 ms of video (the muxer's default keeps up to 5 s in memory),
    each written through."""

    def __init__(self, path: Path, codec: str = "libx264"):
        from fractions import Fraction

        import av

        self.c = av.open(str(path), mode="w", options={"flush_packets": "1", "cluster_time_limit": "100"})
        self.s = self.c.add_stream(codec, rate=Fraction(10))
        self.s.options, self.s.pix_fmt = dict(LIVE_OPTIONS[codec]), "yuv420p"
        self.s.width = self.s.height = 64

    def write(self, frames: np.ndarray) -> None:
        import av

        for f in frames:
            for p in self.s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                self.c.mux(p)

    def close(self) -> None:
        for p in self.s.encode():
            self.c.mux(p)
        self.c.close()


@pytest.mark.parametrize("suffix, codec", [(".mp4", "libx264"), (".mkv", "libx264"), (".webm", "libvpx"),
                                           (".webm", "libvpx-vp9")])
def test_follow_a_growing_video_file_ends_with_the_one_shot_result(full_scene, tmp_path, suffix, codec):
    if encoder_missing(codec):
        pytest.skip(encoder_missing(codec))
    path, store = tmp_path / f"capture{suffix}", tmp_path / "v.zarr"
    writer = VideoWriter(full_scene, path, interval=0.15, codec=codec)
    steps = []
    writer.start()
    got = F.follow(str(path), _settings(store), idle=3.0, on_step=lambda st, r: steps.append(st))
    writer.join(timeout=60)
    assert got.result["frames"] == FRAMES and got.steps[-1].last and "no new frame" in got.ended_by
    assert len(got.steps) >= 2 and all(st.frames in (8, 14, 20, 26) for st in got.steps[:-1])
    assert sum(st.computed_windows for st in got.steps) == 5  # every window once: the early frames decode the same
    one = run_video(str(path), _settings(tmp_path / "one.zarr"), plain=True)
    a, b = _stitched(store, got.result), _stitched(tmp_path / "one.zarr", one)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_what_cannot_be_followed_is_refused_in_one_line(full_scene, tmp_path, capsys):
    from depthsync_flows import cli
    from depthsync_tasks.outputs.visualize import write_video

    plain = tmp_path / "plain.mp4"
    write_video(np.zeros((3, 32, 32, 3), np.uint8), plain, fps=10)  # moov, no mvex: a plain mp4
    pipe = tmp_path / "pipe"
    os.mkfifo(pipe)
    for target, says in ((plain, "a plain mp4 cannot be followed"), (pipe, "a named pipe is followed through a copy")):
        assert cli.main(["run", str(target), "--store", str(tmp_path / "s.zarr"), "--follow"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("depthsync: error:") and says in err[0], err
    assert F.mp4_fragmented(str(plain)) is False
    from depthsync_tasks.outputs.visualize import VideoWriter as Mp4Writer

    frag = Mp4Writer(tmp_path / "frag.mp4", 10.0, live=True)
    frag.write(np.zeros((2, 32, 32, 3), np.uint8))  # still being written: mvex in its moov
    assert F.mp4_fragmented(str(frag.path)) is True and F.not_followable(str(frag.path)) is None
    frag.close()
    (tmp_path / "empty.mp4").write_bytes(b"")  # nothing yet: followed once it says
    assert F.mp4_fragmented(str(tmp_path / "empty.mp4")) is None
    assert "avi" in F.not_followable(str(tmp_path / "x.avi"))


@pytest.mark.parametrize("argv, says", [
    (["--follow-idle", "0"], "--follow-idle 0.0: expected a number of seconds > 0"),
    ([], "--follow reads a folder that is being written or a video file that grows"),
])
def test_bad_follow_input_is_one_line(full_scene, tmp_path, capsys, argv, says):
    from depthsync_flows import cli

    target = str(full_scene) if argv else str(next((full_scene / "rgb").iterdir()))  # a folder, or a file
    assert cli.main(["run", target, "--store", str(tmp_path / "s.zarr"), "--follow", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("depthsync: error:") and says in err[0], err
