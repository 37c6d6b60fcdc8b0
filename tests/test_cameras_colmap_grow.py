"""The ``colmap`` estimator's speed options and a video that grows (issue 42): an estimate of a grown video
reuses the features and matches of the estimate of its prefix (counted in the database), registers the new
frames, and agrees with an estimate from scratch."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from test_cameras_estimators import HAVE_PYCOLMAP, _textured_room

pytestmark = pytest.mark.skipif(not HAVE_PYCOLMAP, reason="pycolmap is not installed (pip install 'depthsync[colmap]')")


def _sim3_centres(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(RMS of the camera centres ``a`` [n,3] after the similarity that best maps them onto ``b``, the RMS
    spread of ``b`` about its mean)."""
    ma, mb = a.mean(0), b.mean(0)
    A, B = a - ma, b - mb
    U, S, Vt = np.linalg.svd(B.T @ A)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = (S * np.diag(D)).sum() / (A ** 2).sum()
    res = B - s * A @ R.T
    return float(np.sqrt((res ** 2).sum(1).mean())), float(np.sqrt((B ** 2).sum(1).mean()))


def _max_relative_rotation_deg(p: np.ndarray, q: np.ndarray) -> float:
    """The largest disagreement (degrees) of consecutive frames' relative rotations between c2w poses p, q."""
    worst = 0.0
    for i in range(len(p) - 1):
        a = p[i, :3, :3].T @ p[i + 1, :3, :3]
        b = q[i, :3, :3].T @ q[i + 1, :3, :3]
        worst = max(worst, float(np.degrees(Rotation.from_matrix(a.T @ b).magnitude())))
    return worst


@pytest.fixture(scope="module")
def room():
    return _textured_room(T=18, H=120, W=160)


def test_speed_fast_sets_what_is_left_unset_and_a_given_option_wins():
    from depthsync_plugins.builtin.colmap import SPEEDS, ColmapCameras

    fast = ColmapCameras(speed="fast")
    assert {k: getattr(fast, k) for k in SPEEDS["fast"]} == SPEEDS["fast"]
    assert fast.features < ColmapCameras().features and fast.quadratic_overlap is False
    assert ColmapCameras(speed="fast", features=2048).features == 2048
    # the default is COLMAP's as before the speed option: 2048 features, overlap 10, quadratic overlap on
    d = ColmapCameras()
    assert (d.features, d.overlap, d.quadratic_overlap, d.max_image_size, d.ba_iterations) == (2048, 10, True, 0, 0)
    for bad in ({"speed": "ludicrous"}, {"max_image_size": 10}, {"quadratic_overlap": "yes"},
                {"grow_map": "sometimes"}, {"ba_iterations": -1}):
        with pytest.raises(ValueError, match="colmap: "):
            ColmapCameras(**bad)


def test_the_speed_options_go_into_the_camera_key_and_none_changes_the_default_key():
    from depthsync_flows.components import ComponentSpec

    def ident(options):
        return ComponentSpec("cameras", "colmap", options).identity()

    assert ident({}) == {"kind": "cameras", "name": "colmap", "version": "1", "options": {}}
    assert ident({"speed": "fast"}) != ident({}) != ident({"max_image_size": 320})


def test_a_grown_video_reuses_the_prefix_and_agrees_with_a_fresh_estimate(room, tmp_path):
    from depthsync_plugins.builtin.colmap import ColmapCameras

    frames, truth, _ = room
    est = ColmapCameras(threads=2, overlap=4)  # grow_map=remap, the default
    video = tmp_path / "store.cameras" / "video"  # the flow's layout: one folder per camera key
    first = est.estimate(frames[:10], None, str(video / "key10"))
    assert first.registered.all() and "reused" not in first.info
    second = est.estimate(frames[:14], None, str(video / "key14"))
    third = est.estimate(frames, None, str(video / "key18"))
    for cams, before in ((second, 10), (third, 14)):
        reused = cams.info["reused"]
        assert reused["frames"] == before and reused["images_with_features"] == before, reused
        assert cams.info["features"]["images_with_features"] == len(cams.poses)
        assert cams.registered.all(), cams.info
    assert third.info["reused"]["from"].endswith("key14")
    # each new frame's features were extracted once: the grown database holds one keypoint set per frame
    scratch = ColmapCameras(threads=2, overlap=4).estimate(frames, None, str(tmp_path / "scratch" / "k"))
    assert scratch.info["features"] == third.info["features"]  # the same images and the same pairs matched
    assert "reused" not in scratch.info
    centres = _sim3_centres(third.poses[:, :3, 3], scratch.poses[:, :3, 3])
    assert centres[0] < 0.02 * centres[1], centres  # 2 % of the path's spread
    assert _max_relative_rotation_deg(third.poses, scratch.poses) < 0.5
    # against the truth, no worse than from scratch (both about 1 degree at 120x160)
    assert _max_relative_rotation_deg(third.poses, truth) < _max_relative_rotation_deg(scratch.poses, truth) + 0.25


def test_the_flow_gives_each_key_of_a_video_a_sibling_folder(tmp_path):
    """What :meth:`ColmapCameras._prefix` looks through: the flow's workdirs of one video, one per camera key,
    share their parent (a grown input's decode has a new content key, so a new camera key and folder)."""
    from depthsync_flows.tasks.cameras import workdir

    a, b = workdir(str(tmp_path / "s.zarr"), "clip", "k1"), workdir(str(tmp_path / "s.zarr"), "clip", "k2")
    assert a != b and Path(a).parent == Path(b).parent
    assert Path(workdir(str(tmp_path / "s.zarr"), "other", "k1")).parent != Path(a).parent


def test_a_prefix_with_other_settings_or_other_frames_is_not_reused(room, tmp_path):
    from depthsync_plugins.builtin.colmap import MANIFEST, ColmapCameras

    frames, _, _ = room
    video = tmp_path / "video"
    ColmapCameras(threads=2, overlap=4).estimate(frames[:10], None, str(video / "a"))
    other = ColmapCameras(threads=2, overlap=3).estimate(frames[:12], None, str(video / "b"))
    assert "reused" not in other.info  # another overlap: another database
    m = json.loads((video / "a" / MANIFEST).read_text())
    assert len(m["digests"]) == 10
    edited = frames[:12].copy()
    edited[3] = 255 - edited[3]
    again = ColmapCameras(threads=2, overlap=4).estimate(edited, None, str(video / "c"))
    assert "reused" not in again.info  # frame 3 differs: not a prefix
    off = ColmapCameras(threads=2, overlap=4, grow=False).estimate(frames[:12], None, str(video / "d"))
    assert "reused" not in off.info


def test_cameras_eval_reads_ad_hoc_colmap_settings_and_tables_the_stages():
    from benchmarks.cameras_eval import SETTINGS, setting_of, timing_table

    assert setting_of("colmap-global") == SETTINGS["colmap-global"]
    assert setting_of("colmap-selfcal@speed=fast@overlap=3@quadratic_overlap=true") == (
        "colmap", {"speed": "fast", "overlap": 3, "quadratic_overlap": True}, False)
    assert setting_of("colmap@features=512")[2] is True  # handed the input's camera
    for bad in ("colmap-fast", "tracks@window=3", "colmap@features"):
        with pytest.raises(SystemExit, match="--settings"):
            setting_of(bad)
    cam = {"frames": 300, "size": [480, 640], "seconds": 120.0, "seconds_per_100": 40.0, "cpu_s_per_100": 70.0,
           "peak_rss_mb": 900, "load_avg_start": 2.0, "load_avg": 3.5,
           "info": {"seconds": {"images": 2.0, "extract": 50.0, "match": 30.0, "map": 38.0}},
           "accuracy": {"registered": 300, "ate": 0.05, "gt_path": 0.89, "rpe_trans": 0.006, "gt_step": 0.003}}
    row = timing_table({"tum": {"cameras": {"colmap-selfcal@speed=fast": cam}}}).splitlines()[-1]
    assert row == ("| tum | 300 | 480x640 | `colmap-selfcal@speed=fast` | 2.0 | 50.0 | 30.0 | 38.0 | 120.0 | 300 | "
                   "5.00 / 0.89 | 0.60 / 0.30 | 40.0 | 70.0 | 900 | 2.0–3.5 |")


def test_compare_cameras_is_free_of_a_similarity_and_sees_a_rotation_error():
    from benchmarks.cameras_eval import compare_cameras

    _, truth, _ = _textured_room(T=6, H=16, W=16)
    S = np.eye(4)
    S[:3, :3], S[:3, 3] = 2.0 * Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix(), [1, 2, 3]
    moved = S @ truth
    moved[:, :3, :3] /= 2.0  # a similarity of the world: the rotations stay rotations
    same = compare_cameras(moved, truth)
    assert same["frames"] == 6 and same["centre_rms_over_spread"] < 1e-9 and same["rel_rot_max_deg"] < 1e-4
    off = truth.copy()
    off[3, :3, :3] = off[3, :3, :3] @ Rotation.from_euler("y", 1.0, degrees=True).as_matrix()
    off[5] = np.nan  # not registered: left out
    d = compare_cameras(off, truth)
    assert d["frames"] == 5 and d["rel_rot_max_deg"] == pytest.approx(1.0, abs=1e-4)
