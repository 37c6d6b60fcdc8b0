"""``depthsync run --follow --export mp4|npz|png16`` (issue 41, part 2): the live files grow while a writer
adds frames; when following ends the exports are those ``depthsync export`` writes for a one-shot run of the
whole folder, and the live folder is gone; a SIGTERM mid-follow leaves no file under an export's final name,
and a rerun goes on and finishes them."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import BIN, sigterm_once
from depthsync_flows import export as E
from depthsync_flows.follow_export import STATE, live_folder
from depthsync_flows.video import run_video
from test_follow import ARGS, FRAMES, OVERLAP, WINDOW, Writer, _settings, full_scene  # noqa: F401

FORMATS = ["mp4", "npz", "png16"]
EXPORT = [a for f in FORMATS for a in ("--export", f)]


def mp4_frames(path: Path) -> int:
    """The frames an mp4 being written decodes to now (0 while it cannot be read)."""
    import av

    try:
        with av.open(str(path)) as c:
            return sum(1 for _ in c.decode(video=0))
    except (av.FFmpegError, OSError):
        return 0


class Watcher(threading.Thread):
    """Notes, while the follow runs, how many frames the live folder said it held (``follow.json``) and how
    many png16 frames were there."""

    def __init__(self, folder: Path):
        super().__init__(daemon=True)
        self.folder, self.seen, self.stop = folder, [], threading.Event()
        self.mp4 = 0  # the most frames a player could read from the live mp4 while it was written

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                st = json.loads((self.folder / STATE).read_text())
                pngs = len(list((self.folder / f"{st['video']}_png16").glob("*.png")))
                if not self.seen or self.seen[-1] != (st["frames"], pngs):
                    self.seen.append((st["frames"], pngs))
                if st["frames"]:
                    self.mp4 = max(self.mp4, mp4_frames(self.folder / f"{st['video']}_depth.mp4"))
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.02)


@pytest.fixture(scope="module")
def one_shot(full_scene, tmp_path_factory):  # noqa: F811
    """``depthsync export`` (its code: ``flows.export.export``) of a one-shot run of the whole folder."""
    base = tmp_path_factory.mktemp("one")
    store = base / "one.zarr"
    r = run_video(str(full_scene), _settings(store), plain=True)
    E.export(str(store), FORMATS, str(base / "exports"), r["video"], stitched=r["stitched"])
    return base / "exports", r["video"]


def assert_same_exports(got: Path, video: str, ref: Path, ref_video: str) -> None:
    """The files of two exports hold the same values: npz members, png16 bytes and scale, mp4 frames."""
    import av

    a, b = np.load(got / f"{video}_depth.npz"), np.load(ref / f"{ref_video}_depth.npz")
    for name in ("depth", "disparity", "intrinsics", "fps"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    pa, pb = sorted((got / f"{video}_png16").glob("*.png")), sorted((ref / f"{ref_video}_png16").glob("*.png"))
    assert len(pa) == len(pb) == FRAMES
    assert all(x.read_bytes() == y.read_bytes() for x, y in zip(pa, pb))
    ja, jb = (json.loads((d / f"{n}_png16" / "depth.json").read_text()) for d, n in ((got, video), (ref, ref_video)))
    assert ja["scale"] == jb["scale"] and ja["frames"] == jb["frames"]

    def frames(p: Path) -> np.ndarray:
        with av.open(str(p)) as c:
            return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])

    fa, fb = frames(got / f"{video}_depth.mp4"), frames(ref / f"{ref_video}_depth.mp4")
    assert fa.shape[0] == FRAMES
    np.testing.assert_array_equal(fa, fb)
    ma, mb = (json.loads((d / f"{n}_depth.mp4.json").read_text()) for d, n in ((got, video), (ref, ref_video)))
    assert ma["range"] == mb["range"]


def _cli_run(argv: list[str]) -> int:
    from depthsync_flows import cli

    return cli.main(argv)


def test_follow_export_grows_then_equals_the_one_shot_export(full_scene, one_shot, tmp_path, capsys):  # noqa: F811
    folder, store, out = tmp_path / "capture", tmp_path / "f.zarr", tmp_path / "exports"
    writer = Writer(full_scene, folder, interval=0.15)
    watch = Watcher(live_folder(str(out), "capture"))
    writer.start()
    watch.start()
    try:
        rc = _cli_run(["run", str(folder), "--store", str(store), "--follow", "--follow-idle", "3", *ARGS, *EXPORT,
                       "--export-dir", str(out)])
    finally:
        watch.stop.set()
        writer.join(timeout=60)
    cap = capsys.readouterr()
    assert rc == 0, cap.err[-3000:]
    r = json.loads(cap.out)
    # the live files grew while the folder did: frames 0-5 final after the first window, more after later ones
    grown = [n for n, _ in watch.seen if n > 0]  # 0: the folder made, before the first window's frames
    assert grown and grown[0] >= WINDOW - OVERLAP and grown == sorted(grown), watch.seen
    assert len(set(grown)) >= 2, watch.seen
    assert all(p >= n for n, p in watch.seen)  # png16 frames written before follow.json says so
    assert watch.mp4 >= WINDOW - OVERLAP - 1  # the live mp4 played while it was written (its last frame pending)
    assert not live_folder(str(out), r["video"]).exists()  # the finished exports replace the live folder
    ref, ref_video = one_shot
    assert_same_exports(out, r["video"], ref, ref_video)


def _env() -> dict:
    return {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1", "OMP_NUM_THREADS": "1",
            "PYTHONUNBUFFERED": "1", "PYTHONPATH": os.pathsep.join(sys.path)}


@pytest.mark.slow
def test_sigterm_leaves_no_complete_export_and_a_rerun_finishes_it(full_scene, one_shot, tmp_path):  # noqa: F811
    folder, store, out = tmp_path / "capture", str(tmp_path / "term.zarr"), tmp_path / "exports"
    live = live_folder(str(out), "capture")
    writer = Writer(full_scene, folder, interval=0.1)
    writer.start()
    cmd = [str(BIN / "depthsync"), "run", str(folder), "--store", store, "--follow", "--follow-idle", "60", *ARGS,
           *EXPORT, "--export-dir", str(out)]
    def held() -> int:
        try:
            return json.loads((live / STATE).read_text())["frames"]
        except (OSError, ValueError, KeyError):
            return 0

    frames, _, err, rc = sigterm_once(cmd, _env(), held, lambda n: n >= 2 * (WINDOW - OVERLAP))  # two runs' frames
    writer.join(timeout=60)
    assert (frames or 0) >= 2 * (WINDOW - OVERLAP), err[-3000:]
    assert rc == 130, err[-3000:]
    assert "Traceback" not in err
    # nothing under an export's final name; the live folder says it is not complete
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == [live.name]
    st = json.loads((live / STATE).read_text())
    assert st["complete"] is False and 0 < st["frames"] < FRAMES
    assert len(list((live / "capture_png16").glob("*.png"))) >= st["frames"]
    # a rerun goes on from the live folder and ends with the finished exports
    again = subprocess.run([*cmd[:cmd.index("60")], "1", *cmd[cmd.index("60") + 1:]], env=_env(), capture_output=True,
                           text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"going on from frame {st['frames']}" in again.stderr
    assert not live.exists()
    ref, ref_video = one_shot
    assert_same_exports(out, "capture", ref, ref_video)


def test_formats_without_live_files_are_written_at_the_end(full_scene, tmp_path, capsys):  # noqa: F811
    import shutil

    folder, out = tmp_path / "capture", tmp_path / "exports"
    shutil.copytree(full_scene, folder)
    (folder / "DONE").write_text("")  # following ends at once: one run on all the frames
    rc = _cli_run(["run", str(folder), "--store", str(tmp_path / "m.zarr"), "--follow", "--follow-marker", "DONE",
                   *ARGS, "--export", "exr", "--export", "png16", "--export-dir", str(out)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err[-3000:]
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["capture_exr", "capture_png16"]
    assert len(list((out / "capture_exr").glob("*.exr"))) == FRAMES
