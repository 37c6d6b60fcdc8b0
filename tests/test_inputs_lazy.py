"""Lazy inputs (issue 11, part 1): ``open_input(..., lazy=True)`` reads only the frames asked for and
gives the same values as the eager read, for every input kind."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from depthsync_tasks.inputs import InputError, open_input
from depthsync_tasks.inputs.lazy import LazyFrames
from depthsync_tasks.inputs.video import VideoFrames
from depthsync_tasks.inputs.synthetic import render_scene

torch.set_num_threads(1)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
REAL = [DATA / "tum_fr1_rpy", DATA / "7scenes_redkitchen"]


@pytest.fixture(scope="module")
def scene():
    return render_scene(31, num_frames=10, height=48, width=64)


def _same(eager, lazy):
    assert isinstance(lazy.frames, LazyFrames) and lazy.frames.shape == eager.frames.shape
    assert lazy.frames.dtype == eager.frames.dtype
    np.testing.assert_array_equal(np.asarray(lazy.frames), eager.frames)
    np.testing.assert_array_equal(np.concatenate([c for _, c in lazy.frames.chunks(3)]), eager.frames)
    np.testing.assert_array_equal(lazy.frames[2:5], eager.frames[2:5])
    np.testing.assert_array_equal(lazy.frames[-1], eager.frames[-1])
    if eager.gt_depth is None:
        assert lazy.gt_depth is None
    else:
        assert lazy.gt_depth.dtype == eager.gt_depth.dtype
        np.testing.assert_array_equal(np.asarray(lazy.gt_depth), eager.gt_depth)
        np.testing.assert_array_equal(lazy.gt_depth[3:4], eager.gt_depth[3:4])
    for name in ("intrinsics", "gt_poses"):
        a, b = getattr(eager, name), getattr(lazy, name)
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_array_equal(a, b)
    assert (eager.kind, eager.fps) == (lazy.kind, lazy.fps)
    assert eager.content_hash() == lazy.content_hash()


@pytest.mark.parametrize("kw", [{}, {"resolution": (24, 32)}, {"stride": 2, "max_frames": 4}, {"resolution": 40}])
def test_generic_folder_lazy_equals_eager(tmp_path, scene, kw):
    folder = scene.write_folder(tmp_path / "gen")
    _same(open_input(folder, **kw), open_input(folder, lazy=True, **kw))


def test_tum_7scenes_and_image_folders_lazy_equal_eager(tmp_path, scene):
    seven = tmp_path / "seq-01"
    seven.mkdir()
    tum = tmp_path / "rgbd_dataset_freiburg1_x"
    (tum / "rgb").mkdir(parents=True)
    (tum / "depth").mkdir()
    images = tmp_path / "images"
    images.mkdir()
    rgb_lines, depth_lines = [], []
    for t in range(scene.num_frames):
        cv2.imwrite(str(seven / f"frame-{t:06d}.color.png"), scene.rgb[t][..., ::-1])
        mm = np.round(scene.depth[t] * 1000).astype(np.uint16)
        mm[0, :3] = 65535
        cv2.imwrite(str(seven / f"frame-{t:06d}.depth.png"), mm)
        np.savetxt(seven / f"frame-{t:06d}.pose.txt", scene.poses[t])
        ts = 100.0 + t / 30.0
        cv2.imwrite(str(tum / "rgb" / f"{ts:.6f}.png"), scene.rgb[t][..., ::-1])
        cv2.imwrite(str(tum / "depth" / f"{ts:.6f}.png"), np.round(scene.depth[t] * 5000).astype(np.uint16))
        rgb_lines.append(f"{ts:.6f} rgb/{ts:.6f}.png")
        depth_lines.append(f"{ts:.6f} depth/{ts:.6f}.png")
        cv2.imwrite(str(images / f"img{t}.png"), scene.rgb[t][..., ::-1])
    (tum / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (tum / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    for folder in (seven, tum, images):
        for kw in ({}, {"resolution": (24, 32), "stride": 3}):
            _same(open_input(folder, **kw), open_input(folder, lazy=True, **kw))


@pytest.mark.parametrize("path", REAL, ids=lambda p: p.name)
def test_real_sequences_lazy_equal_eager(path):
    if not path.is_dir():
        pytest.skip(f"{path} not found")
    kw = {"resolution": (96, 128), "stride": 5, "max_frames": 12}
    _same(open_input(path, **kw), open_input(path, lazy=True, **kw))


def test_video_lazy_equals_eager_and_decodes_once_in_order(tmp_path, scene, monkeypatch):
    path = scene.write_video(tmp_path / "v.mp4", fps=12)
    for kw in ({}, {"resolution": (24, 32), "stride": 2, "max_frames": 4}):
        eager, lazy = open_input(path, **kw), open_input(path, lazy=True, **kw)
        _same(eager, lazy)
    lazy = open_input(path, lazy=True)
    assert isinstance(lazy.frames, VideoFrames) and lazy.frames.decoded is None
    from depthsync_tasks.inputs import video as video_mod

    passes = []
    orig = video_mod.iter_video
    monkeypatch.setattr(video_mod, "iter_video", lambda *a, **k: (passes.append(1), orig(*a, **k))[1])
    starts = [a for a, _ in lazy.frames.chunks(4)]
    assert starts == [0, 4, 8] and len(passes) == 1 and lazy.frames.decoded == scene.num_frames


def test_lazy_reads_only_the_frames_asked_for(tmp_path, scene, monkeypatch):
    from depthsync_tasks.inputs import folders

    folder = scene.write_folder(tmp_path / "gen")
    seen = []
    orig = folders.read_rgb
    monkeypatch.setattr(folders, "read_rgb", lambda p: (seen.append(Path(p).name), orig(p))[1])
    lazy = open_input(folder, lazy=True)
    assert seen == ["000000.png"]  # the first frame gives the size
    seen.clear()
    lazy.frames[6:8]
    assert seen == ["000006.png", "000007.png"]


def test_lazy_checks_sizes_on_read(tmp_path, scene):
    folder = scene.write_folder(tmp_path / "gen")
    cv2.imwrite(str(folder / "rgb" / "000005.png"), np.zeros((10, 10, 3), np.uint8))
    lazy = open_input(folder, lazy=True)  # only the first frame is read up front
    lazy.frames[0:5]
    with pytest.raises(InputError, match=r"000005\.png: colour frame of shape \(10, 10\), expected \(48, 64\)"):
        lazy.frames[4:7]
    with pytest.raises(InputError, match="000005.png"):
        open_input(folder)  # the eager read says the same


def test_lazy_frames_indexing():
    lf = LazyFrames(5, (2,), np.float32, lambda a, b: np.arange(a, b, dtype=np.float32)[:, None].repeat(2, 1))
    assert lf.shape == (5, 2) and len(lf) == 5 and lf.ndim == 2
    np.testing.assert_array_equal(lf[1:3][:, 0], [1, 2])
    assert lf[4:2].shape == (0, 2) and lf[::2].shape == (3, 2)
    with pytest.raises(IndexError):
        lf[5]
    with pytest.raises(TypeError):
        lf[[1, 2]]
    doubled = lf.map(lambda x: x * 2)
    np.testing.assert_array_equal(np.asarray(doubled)[:, 0], [0, 2, 4, 6, 8])
    with pytest.raises(ValueError):
        next(lf.chunks(0))
