"""Camera estimators (issue 42 part 1): the fourth plugin kind, the ``file`` readers against files written
in COLMAP's and TUM's conventions, the camera task (cached, reused across presets, kept after a kill),
``colmap`` on synthetic frames, and an estimator that fails."""
from __future__ import annotations

import importlib
import json
import logging
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import SMALL, small_settings

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_CAMERAS = ROOT / "tests" / "plugins" / "depthsync-sample-cameras"

try:
    import pycolmap  # noqa: F401

    HAVE_PYCOLMAP = True
except ImportError:
    HAVE_PYCOLMAP = False


def _poses(n: int, seed: int = 0) -> np.ndarray:
    """``n`` camera-to-world poses of a camera walking and turning."""
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, (n, 3))).as_matrix()
    out[:, :3, 3] = rng.normal(0, 2.0, (n, 3))
    return out


# ---------------------------------------------------------------- the readers, in the tools' conventions
def _num(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in values)


def _colmap_w2c(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP's image pose: world-to-camera quaternion (qw, qx, qy, qz) and translation."""
    R = c2w[:3, :3].T
    t = -R @ c2w[:3, 3]
    qx, qy, qz, qw = Rotation.from_matrix(R).as_quat()  # scipy: scalar last
    return np.array([qw, qx, qy, qz]), t


def test_file_reads_a_colmap_text_model(tmp_path):
    from depthsync_plugins.builtin.cameras import FileCameras

    T, H, W = 6, 48, 64
    truth = _poses(T)
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    # a model made at twice the run's resolution; COLMAP's principal point has the top-left pixel's centre at 0.5
    (model / "cameras.txt").write_text("# Camera list with one line of data per camera:\n"
                                       "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                                       "1 SIMPLE_RADIAL 128 96 110.0 64.0 48.0 0.01\n")
    lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, "
             "NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
    for t in range(T):
        if t == 3:  # COLMAP did not register this frame
            continue
        q, tr = _colmap_w2c(truth[t])
        lines.append(f"{t + 1} {_num(q)} {_num(tr)} 1 frame_{t + 1:04d}.png")
        lines.append("10.5 20.5 -1 30.0 40.0 7")
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    est = FileCameras(path=str(model))
    cams = est.estimate(np.zeros((T, H, W, 3), np.uint8))
    assert cams.registered.tolist() == [True, True, True, False, True, True]
    np.testing.assert_allclose(cams.poses[cams.registered], truth[cams.registered], atol=1e-9)
    # f and c scaled by 1/2, the principal point moved to pixel centres at integer coordinates
    np.testing.assert_allclose(cams.intrinsics, [[55.0, 0, 31.5], [0, 55.0, 23.5], [0, 0, 1]])
    assert cams.info["camera_model"] == "SIMPLE_RADIAL" and cams.info["intrinsics"] == "file"
    # the input's own camera wins over the model's
    K = np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]])
    assert np.array_equal(est.estimate(np.zeros((T, H, W, 3), np.uint8), K).intrinsics, K)
    # a stride: frames 0, 2, 4 are images 1, 3, 5
    strided = FileCameras(path=str(model), step=2).estimate(np.zeros((3, H, W, 3), np.uint8))
    np.testing.assert_allclose(strided.poses, truth[[0, 2, 4]], atol=1e-9)


def test_file_reads_a_colmap_binary_model(tmp_path):
    from depthsync_plugins.builtin.cameras import FileCameras

    T = 4
    truth = _poses(T, seed=3)
    model = tmp_path / "model"
    model.mkdir()
    # COLMAP's binary layout: cameras.bin (id, model id, width, height, params), images.bin (id, qvec, tvec,
    # camera id, null-terminated name, 2D points)
    with open(model / "cameras.bin", "wb") as f:
        f.write(struct.pack("<Q", 1))
        f.write(struct.pack("<iiQQ", 7, 1, 64, 48))  # PINHOLE fx fy cx cy
        f.write(struct.pack("<4d", 60.0, 62.0, 32.0, 24.0))
    with open(model / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", T))
        for t in range(T):
            q, tr = _colmap_w2c(truth[t])
            f.write(struct.pack("<i7di", t + 10, *q, *tr, 7))
            f.write(f"img{t:03d}.jpg".encode() + b"\0")
            f.write(struct.pack("<Q", 2))
            f.write(struct.pack("<ddq", 1.0, 2.0, -1) * 2)
    cams = FileCameras(path=str(model)).estimate(np.zeros((T, 48, 64, 3), np.uint8))
    assert cams.registered.all()
    np.testing.assert_allclose(cams.poses, truth, atol=1e-9)
    np.testing.assert_allclose(cams.intrinsics, [[60.0, 0, 31.5], [0, 62.0, 23.5], [0, 0, 1]])


def test_file_reads_a_tum_trajectory_and_a_poses_txt(tmp_path):
    from depthsync_plugins.builtin.cameras import FileCameras

    T = 5
    truth = _poses(T, seed=5)
    tum = tmp_path / "groundtruth.txt"
    rows = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for t in range(T):
        qx, qy, qz, qw = Rotation.from_matrix(truth[t, :3, :3]).as_quat()  # camera-to-world, scalar last
        rows.append(f"{1305031102.175304 + t / 30:.6f} {_num(truth[t, :3, 3])} {_num([qx, qy, qz, qw])}")
    tum.write_text("\n".join(rows) + "\n")
    frames = np.zeros((T + 1, 32, 32, 3), np.uint8)  # one frame more than the trajectory
    cams = FileCameras(path=str(tum)).estimate(frames)
    assert cams.info["format"] == "tum" and cams.registered.tolist() == [True] * T + [False]
    np.testing.assert_allclose(cams.poses[:T], truth, atol=1e-9)
    assert cams.info["intrinsics"] == "default"
    poses_txt = tmp_path / "poses.txt"
    poses_txt.write_text("\n".join(_num(p.ravel()) for p in truth) + "\n")
    cams = FileCameras(path=str(poses_txt), first=1).estimate(frames[:3])
    assert cams.info["format"] == "poses"
    np.testing.assert_allclose(cams.poses, truth[1:4], atol=0)


def test_file_refuses_what_it_cannot_read(tmp_path):
    from depthsync_plugins.builtin.cameras import FileCameras
    from depthsync_tasks.geometry.cameras_io import CameraFileError

    with pytest.raises(FileNotFoundError, match="does not exist"):
        FileCameras(path=str(tmp_path / "nothing"))
    bad = tmp_path / "traj.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(CameraFileError, match="not a COLMAP model folder, a TUM trajectory"):
        FileCameras(path=str(bad)).estimate(np.zeros((2, 8, 8, 3), np.uint8))
    with pytest.raises(CameraFileError, match="not a COLMAP model"):
        FileCameras(path=str(tmp_path)).estimate(np.zeros((2, 8, 8, 3), np.uint8))


# ---------------------------------------------------------------- a third-party estimator package
@pytest.fixture(scope="module")
def sample_cameras(tmp_path_factory):
    """The sample estimator package installed (a real wheel build) into a private folder on sys.path."""
    from depthsync_flows import components

    target = tmp_path_factory.mktemp("site-cameras")
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                           "--target", str(target), str(SAMPLE_CAMERAS)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    shutil.rmtree(SAMPLE_CAMERAS / "build", ignore_errors=True)
    sys.path.insert(0, str(target))
    importlib.invalidate_caches()
    components.clear()
    yield target
    sys.path.remove(str(target))
    for mod in [m for m in sys.modules if m.startswith("depthsync_sample_cameras")]:
        del sys.modules[mod]
    importlib.invalidate_caches()
    components.clear()


def test_a_camera_estimator_from_a_separate_package(sample_cameras, monkeypatch, capsys):
    from depthsync_flows import cli, components
    from depthsync_plugins import get_plugin_manager, get_registry

    monkeypatch.delenv("DEPTHSYNC_DISABLE_PLUGIN_AUTOLOAD", raising=False)
    reg = get_registry(get_plugin_manager())
    entry = reg.get("cameras", "sample-slide")
    assert entry.package == "depthsync-sample-cameras 0.1.0" and entry.plugin_name == "sample_cameras"
    assert {"input", "file", "colmap"} <= set(reg.names("cameras"))
    est = reg.create("cameras", "sample-slide", speed=0.1)  # checked against CameraEstimator
    assert est.estimate(np.zeros((3, 8, 8, 3), np.uint8)).poses[2, 0, 3] == pytest.approx(0.2)
    with pytest.raises(Exception, match="CameraEstimator: missing estimate"):
        from depthsync_plugins.checks import check_component
        from depthsync_plugins.entries import Entry
        from depthsync_plugins.hookspecs import Registration

        check_component(Entry("cameras", Registration("x", "1", object), "p", "pkg"), type("X", (), {
            "name": "x", "version": "1"})())
    components.clear()
    assert cli.main(["plugins", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {"kind": "cameras", "name": "sample-slide", "status": "ok"}.items() <= next(
        r for r in rows if r["name"] == "sample-slide").items()


def _no_cameras_scene(scene_folder: Path, dst: Path) -> Path:
    """The test scene without its poses and intrinsics (what a user's video gives)."""
    shutil.copytree(scene_folder, dst)
    (dst / "poses.txt").unlink()
    (dst / "intrinsics.txt").unlink()
    return dst


def _calls(store: str | Path) -> int:
    found = list(Path(f"{os.path.realpath(store)}.cameras").glob("*/*/calls"))
    return sum(int(p.read_text()) for p in found)


def test_the_camera_task_is_cached_and_reused_across_presets(sample_cameras, scene_folder, tmp_path, monkeypatch):
    from depthsync_flows.video import run_video
    from depthsync_storage import DepthStore

    monkeypatch.delenv("DEPTHSYNC_DISABLE_PLUGIN_AUTOLOAD", raising=False)
    scene = _no_cameras_scene(scene_folder, tmp_path / "clip")
    store = tmp_path / "store.zarr"
    cams = {"kind": "cameras", "name": "sample-slide", "options": {"speed": 0.02}}
    s = small_settings(store, preset="known-cameras", cameras=cams)
    first = run_video(str(scene), s.to_dict(), plain=True)
    assert "cameras" in first["computed"] and _calls(store) == 1
    assert first["cameras"]["registered"] == SMALL["frames"]
    assert first["cameras"]["intrinsics_source"] == "camera estimator 'sample-slide'"
    v = DepthStore.open(store).video(first["video"])
    rec = v.record(f"cameras/{first['cameras']['key']}")
    assert rec["plugins"]["cameras"]["package"] == "depthsync-sample-cameras 0.1.0"
    # the windows anchored with the estimator's camera (the input has none): f = 0.8 w
    w0 = v.record(f"windows/{first['internals']['windows_set']}/w000")
    assert w0["plugins"]["cameras"]["name"] == "sample-slide"
    K = v.read(f"cameras/{first['cameras']['key']}/intrinsics")
    assert K[0, 0] == pytest.approx(0.8 * SMALL["width"])
    # another configuration that anchors: new windows, the same cameras
    other = small_settings(store, preset="known-cameras", cameras=cams)
    cfg = other.method().override({"post.anchor_min_parallax_ratio": 0.2})
    other.config = cfg.to_dict()
    second = run_video(str(scene), other.to_dict(), plain=True)
    assert "cameras" in second["cached"] and "window" in second["computed"] and _calls(store) == 1
    # a preset that does not anchor runs no camera task; other options are another estimate
    third = run_video(str(scene), small_settings(store, preset="baseline", cameras=cams).to_dict(), plain=True)
    assert "cameras" not in third["computed"] + third["cached"] and "cameras" not in third
    fourth = run_video(str(scene), small_settings(store, preset="known-cameras", cameras={
        **cams, "options": {"speed": 0.03}}).to_dict(), plain=True)
    assert "cameras" in fourth["computed"] and _calls(store) == 2


def test_input_cameras_keep_the_keys_of_before(decoded_store):
    """``--cameras input`` (and no --cameras) is what known-cameras always did: no camera task, the same keys."""
    from depthsync_flows import tasks
    from depthsync_flows.settings import RunSettings

    d = decoded_store
    base = small_settings(d["store"], preset="known-cameras")
    named = small_settings(d["store"], preset="known-cameras",
                           cameras={"kind": "cameras", "name": "input", "options": {}})
    for s in (base, named):
        assert not tasks.uses_cameras(s)
    k = [tasks.windows_key(RunSettings.from_dict(s.to_dict()), d["frames"], d["windows"], d["tracks_set"],
                           d["normals"]) for s in (base, named)]
    assert k[0] == k[1]
    file_cams = small_settings(d["store"], preset="known-cameras",
                               cameras={"kind": "cameras", "name": "file", "options": {"path": d["source"]}})
    assert tasks.uses_cameras(file_cams)
    ref = {"key": "0123456789abcdef"}
    assert tasks.windows_key(file_cams, d["frames"], d["windows"], d["tracks_set"], d["normals"], ref) != k[0]


def test_file_cameras_of_the_inputs_poses_give_the_inputs_result(scene_folder, tmp_path):
    """``--cameras file path=poses.txt`` of the input's own poses.txt anchors exactly as ``input`` does."""
    from depthsync_flows.video import run_video
    from depthsync_storage import DepthStore

    store = tmp_path / "store.zarr"
    a = run_video(str(scene_folder), small_settings(store, preset="known-cameras").to_dict(), plain=True)
    cams = {"kind": "cameras", "name": "file", "options": {"path": str(scene_folder / "poses.txt")}}
    b = run_video(str(scene_folder), small_settings(store, preset="known-cameras", cameras=cams).to_dict(),
                  plain=True)
    assert b["cameras"]["intrinsics_source"] == "input" and b["cameras"]["registered"] == SMALL["frames"]
    assert a["stitched"] != b["stitched"] and "tracks" in b["cached"]
    v = DepthStore.open(store).video(a["video"])
    np.testing.assert_array_equal(v.read(f"{a['stitched']}/depth"), v.read(f"{b['stitched']}/depth"))


_KILLED_RUN = """
import sys, json
sys.path[:0] = {paths!r}
from conftest import small_settings
from depthsync_flows.video import run_video
s = small_settings({store!r}, preset="known-cameras", cameras={cams!r})
run_video({scene!r}, s.to_dict(), plain=True)
"""


def test_a_killed_run_does_not_redo_its_cameras(sample_cameras, scene_folder, tmp_path, monkeypatch):
    from depthsync_flows.video import run_video
    from depthsync_storage import DepthStore

    monkeypatch.delenv("DEPTHSYNC_DISABLE_PLUGIN_AUTOLOAD", raising=False)
    scene = _no_cameras_scene(scene_folder, tmp_path / "clip")
    store = tmp_path / "store.zarr"
    cams = {"kind": "cameras", "name": "sample-slide", "options": {}}
    code = _KILLED_RUN.format(paths=[str(sample_cameras), str(ROOT / "tests")], store=str(store), cams=cams,
                              scene=str(scene))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "DEPTHSYNC_DISABLE_PLUGIN_AUTOLOAD": ""})
    deadline = time.time() + 240
    try:
        while time.time() < deadline and proc.poll() is None:
            if store.exists() and _calls(store) and _cameras_complete(store):
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert _calls(store) == 1
    result = run_video(str(scene), small_settings(store, preset="known-cameras", cameras=cams).to_dict(),
                       plain=True)
    assert "cameras" in result["cached"] and _calls(store) == 1
    assert DepthStore.open(store).video(result["video"]).record(f"cameras/{result['cameras']['key']}")


def _cameras_complete(store: Path) -> bool:
    from depthsync_storage import DepthStore

    try:
        st = DepthStore.open(store)
        for vid in st.video_ids():
            v = st.video(vid)
            if any(v.record(f"cameras/{k}") for k in v.children("cameras")):
                return True
    except Exception:
        return False
    return False


def test_a_failing_estimator_is_one_line(sample_cameras, scene_folder, tmp_path, monkeypatch):
    from depthsync_flows.video import run_video
    from depthsync_plugins import PluginFailure

    monkeypatch.delenv("DEPTHSYNC_DISABLE_PLUGIN_AUTOLOAD", raising=False)
    cams = {"kind": "cameras", "name": "sample-fail", "options": {}}
    with pytest.raises(PluginFailure) as exc:
        run_video(str(scene_folder), small_settings(tmp_path / "s.zarr", preset="known-cameras",
                                                    cameras=cams).to_dict(), plain=True)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith("camera estimator 'sample-fail' (package depthsync-sample-cameras 0.1.0) failed on video")
    assert msg.endswith("RuntimeError: the sample estimator always fails")


def test_without_poses_known_cameras_says_how_to_get_cameras():
    from depthsync_flows import tasks

    from depthsync_tasks.method.presets import get_preset

    why = tasks.anchor_poses_missing(get_preset("known-cameras"), {"has_gt_poses": False}, "clip")
    assert "--cameras colmap" in why and "--cameras file" in why
    assert tasks.anchor_poses_missing(get_preset("known-cameras"), {"has_gt_poses": False}, "clip",
                                      estimated=True) is None


def test_colmap_without_pycolmap_asks_for_it_in_one_line(monkeypatch):
    from depthsync_flows.cli.common import UsageError, check_component

    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap raises ImportError
    with pytest.raises(UsageError) as exc:
        check_component("cameras", "colmap", {}, "--cameras", build=True)
    assert "\n" not in str(exc.value) and "pip install 'depthsync[colmap]'" in str(exc.value)


# ---------------------------------------------------------------- colmap
def _textured_room(T=16, H=192, W=256, seed=0):
    """Frames [T,H,W,3] uint8 of a camera walking inside a box room whose walls carry multi-scale noise, with
    the camera-to-world poses [T,4,4] and the intrinsics [3,3] they were rendered with."""
    rng = np.random.default_rng(seed)
    tex = []
    for _ in range(6):
        img = np.zeros((512, 512), np.float32)
        for s in (4, 16, 64, 256):
            layer = cv2.resize(rng.random((s, s)).astype(np.float32), (512, 512), interpolation=cv2.INTER_CUBIC)
            img += layer / np.sqrt(s)
        img = (img - img.min()) / (img.max() - img.min())
        tex.append(np.stack([img, np.roll(img, 37, 0), np.roll(img, 91, 1)], -1))
    f = 0.9 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    poses = np.tile(np.eye(4), (T, 1, 1))
    frames = np.zeros((T, H, W, 3), np.uint8)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(xs - K[0, 2]) / f, (ys - K[1, 2]) / f, np.ones_like(xs)], -1)
    half = np.array([3.0, 2.0, 4.0])
    for t in range(T):
        a = 0.02 * t
        R = cv2.Rodrigues(np.array([0.01 * t, a, 0.0]))[0]
        c = np.array([0.06 * t - 0.5, 0.02 * t, -1.0 + 0.03 * t])
        poses[t, :3, :3], poses[t, :3, 3] = R, c
        d = rays @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = np.where(d > 0, (half - c) / d, np.where(d < 0, (-half - c) / d, np.inf))
        axis = np.argmin(tt, -1)
        tmin = np.take_along_axis(tt, axis[..., None], -1)[..., 0]
        p = c + d * tmin[..., None]
        out = np.zeros((H, W, 3), np.float32)
        for ax in range(3):
            for sign in (0, 1):
                m = (axis == ax) & ((d[..., ax] > 0) == bool(sign))
                if not m.any():
                    continue
                u_ax, v_ax = [k for k in range(3) if k != ax]
                u = ((p[..., u_ax] / (2 * half[u_ax]) + 0.5) * 511).astype(np.float32)
                v = ((p[..., v_ax] / (2 * half[v_ax]) + 0.5) * 511).astype(np.float32)
                s = cv2.remap(tex[2 * ax + sign], u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
                out[m] = s[m]
        frames[t] = np.clip(out * 255, 0, 255).astype(np.uint8)
    return frames, poses, K


@pytest.mark.skipif(not HAVE_PYCOLMAP, reason="pycolmap is not installed (pip install 'depthsync[colmap]')")
def test_colmap_registers_synthetic_frames(tmp_path):
    from depthsync_plugins.builtin.colmap import ColmapCameras

    frames, truth, K = _textured_room()
    cams = ColmapCameras(threads=2).estimate(frames, None, str(tmp_path / "work"))
    assert cams.registered.sum() >= 14, cams.info
    assert cams.info["camera_model"] == "SIMPLE_RADIAL" and cams.info["reprojection_error_px"] < 1
    assert cams.intrinsics[0, 0] == pytest.approx(K[0, 0], rel=0.05)  # self-calibrated
    # relative rotations between registered frames match the truth's (free of COLMAP's similarity)
    idx = np.flatnonzero(cams.registered)
    for i, j in zip(idx[:-1], idx[1:]):
        est = cams.poses[i, :3, :3].T @ cams.poses[j, :3, :3]
        ref = truth[i, :3, :3].T @ truth[j, :3, :3]
        assert np.degrees(Rotation.from_matrix(est.T @ ref).magnitude()) < 0.5
    # a second call finds the finished reconstruction in its folder and maps nothing again
    again = ColmapCameras(threads=2).estimate(frames, None, str(tmp_path / "work"))
    np.testing.assert_array_equal(again.poses, cams.poses)
    assert again.info["seconds"] == cams.info["seconds"]


@pytest.mark.skipif(not HAVE_PYCOLMAP, reason="pycolmap is not installed (pip install 'depthsync[colmap]')")
def test_sfm_that_fails_ends_in_one_line_and_baseline_depth(tmp_path):
    """A textureless video: COLMAP registers nothing; the run says so and keeps every window as predicted."""
    from depthsync_flows.video import run_video
    from depthsync_storage import DepthStore

    clip = tmp_path / "grey"
    clip.mkdir()
    for t in range(SMALL["frames"]):
        cv2.imwrite(str(clip / f"{t:04d}.png"), np.full((SMALL["height"], SMALL["width"], 3), 128, np.uint8))
    store = tmp_path / "store.zarr"
    cams = {"kind": "cameras", "name": "colmap", "options": {"threads": 2}}
    seen: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = seen.append
    logger = logging.getLogger("depthsync.flows")  # the run's logger outside a flow run
    logger.addHandler(handler)
    try:
        r = run_video(str(clip), small_settings(store, preset="known-cameras", cameras=cams).to_dict(), plain=True)
    finally:
        logger.removeHandler(handler)
    assert r["status"] == "completed" and r["cameras"]["registered"] == 0 and r["cameras"]["why"]
    assert r["cameras"]["intrinsics_source"].startswith("default")
    warned = [rec.getMessage() for rec in seen if rec.levelno == logging.WARNING]
    # the run's last line: why, and what the windows got
    assert seen[-1].levelno == logging.WARNING, [rec.getMessage() for rec in seen]
    assert warned[-1] == ("cameras: colmap registered 0 of 24 frames (fewer than min_registered 3: too little "
                          "texture, or a camera that only turns?); the windows without cameras are left as "
                          "predicted (baseline's depth)"), warned
    v = DepthStore.open(store).video(r["video"])
    for i in range(r["windows"]):
        info = v.record(f"windows/{r['internals']['windows_set']}/w{i:03d}")["info"]
        assert info["cameras"].startswith("no frame of the window registered") and "anchor" not in info.get("post", {})
    base = run_video(str(clip), small_settings(store, preset="baseline").to_dict(), plain=True)
    got, ref = v.read(f"{r['stitched']}/depth"), v.read(f"{base['stitched']}/depth")
    np.testing.assert_array_equal(got, ref)


def test_known_cameras_without_poses_takes_the_default_estimator(sample_cameras, scene_folder, tmp_path,
                                                                  monkeypatch):
    """A run that names no estimator on an input without poses gets ``settings.default_cameras`` (what the
    command line sets to colmap when pycolmap is installed); with none it is refused as before."""
    import argparse

    from depthsync_flows.cli.common import Parser, add_run_options, build_settings
    from depthsync_flows.video import run_video

    from depthsync_tasks.inputs import InputError

    monkeypatch.delenv("DEPTHSYNC_DISABLE_PLUGIN_AUTOLOAD", raising=False)
    scene = _no_cameras_scene(scene_folder, tmp_path / "clip")
    store = tmp_path / "store.zarr"
    with pytest.raises(InputError, match="needs the input's camera poses .* --cameras colmap"):
        run_video(str(scene), small_settings(store, preset="known-cameras").to_dict(), plain=True)
    r = run_video(str(scene), small_settings(store, preset="known-cameras", default_cameras="sample-slide").to_dict(),
                  plain=True)
    assert r["cameras"]["estimator"] == "sample-slide" and "cameras" in r["computed"]
    # the input's poses win over the default, with the keys of before
    with_poses = small_settings(store, preset="known-cameras", default_cameras="sample-slide")
    assert "cameras" not in run_video(str(scene_folder), with_poses.to_dict(), plain=True)
    p = Parser()
    add_run_options(p)
    args = p.parse_args(["--preset", "known-cameras", "--store", str(tmp_path / "cli.zarr")])
    assert isinstance(args, argparse.Namespace)
    assert build_settings(args, "unused").default_cameras == ("colmap" if HAVE_PYCOLMAP else None)
    args = p.parse_args(["--preset", "known-cameras", "--cameras", "input", "--store", str(tmp_path / "cli.zarr")])
    assert build_settings(args, "unused").default_cameras is None


def test_the_run_summary_says_where_the_cameras_came_from(tmp_path):
    """The report `depthsync run` prints names the estimator and the frames it registered."""
    from depthsync_flows.cli.run import video_report

    result = {"video": "clip", "frames": 48, "resolution": [96, 128], "windows": 1, "seconds": 1.0,
              "store": str(tmp_path / "none.zarr"), "stitched": "stitched/k", "computed": ["stitch"], "cached": [],
              "metrics": {}, "cameras": {"estimator": "colmap", "registered": 45, "frames": 48,
                                         "intrinsics_source": "colmap (self-calibrated)", "why": "", "key": "k"}}
    lines = video_report(result).splitlines()
    assert "  cameras: colmap registered 45 of 48 frames; intrinsics from colmap (self-calibrated)" in lines
    assert not any("cameras:" in line for line in video_report({**result, "cameras": None}).splitlines())
