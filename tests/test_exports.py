"""Exports (``depthsync_flows.export``, ``depthsync_tasks.outputs.exports``): each format read back
with its own library (PyAV for mp4, numpy for npz, OpenCV for 16-bit PNG, OpenEXR for exr, plyfile
for ply) and compared with the store; joint bilateral upsampling cached under its own key; metric labels;
bad requests end in one ExportError with nothing written."""
from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from conftest import SMALL, finished_baseline
from depthsync_flows import export as E
from depthsync_flows.export_request import FORMATS, ExportError
from depthsync_flows.tasks import upsampling
from depthsync_storage import DepthStore


@pytest.fixture(scope="module")
def stitched_store(decoded_store, tmp_path_factory):
    """A copy of the decoded store with a finished baseline run (3 windows, stitched)."""
    dst = tmp_path_factory.mktemp("exports") / "store.zarr"
    s, st = finished_baseline(decoded_store, dst)
    d = decoded_store
    v = DepthStore.open(dst).video(d["video_id"])
    return {"store": str(dst), "video": d["video_id"], "path": st["path"], "depth": v.read(f"{st['path']}/depth"),
            "disparity": v.read(f"{st['path']}/disparity"), "K": v.read(f"{d['frames']['path']}/intrinsics"),
            "frames": v.read(f"{d['frames']['path']}/frames"), "gt": v.read(f"{d['frames']['path']}/gt/depth"),
            "config": s.config}


@pytest.fixture(scope="module")
def exported(stitched_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    rec = E.export(stitched_store["store"], list(FORMATS), str(out), output_resolution="processing")
    return {"out": out, "rec": rec[0], **stitched_store}


def test_npz_holds_the_stored_depth_disparity_intrinsics_and_meaning(exported):
    z = np.load(exported["rec"]["files"]["npz"])
    assert z["depth"].dtype == np.float32 and z["depth"].shape == exported["depth"].shape
    np.testing.assert_allclose(z["depth"], exported["depth"], rtol=1e-6)
    np.testing.assert_array_equal(z["disparity"], exported["disparity"])
    np.testing.assert_array_equal(z["intrinsics"], exported["K"])
    assert float(z["fps"]) > 0
    meta = json.loads(str(z["meta"]))
    assert meta["values"] == "relative" and "1 / max(disparity + shift" in meta["conversion"]["formula"]


def test_png16_value_over_scale_gives_the_depth(exported):
    import cv2

    folder = exported["rec"]["files"]["png16"]
    side = json.load(open(os.path.join(folder, "depth.json")))
    img = cv2.imread(os.path.join(folder, "000005.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16 and img.shape == exported["depth"].shape[1:]
    np.testing.assert_allclose(img / side["scale"], exported["depth"][5], atol=0.51 / side["scale"])
    assert (side["values"] == "relative"
            and len([f for f in os.listdir(folder) if f.endswith(".png")]) == SMALL["frames"])


def test_exr_holds_float32_depth(exported):
    import OpenEXR

    with OpenEXR.File(os.path.join(exported["rec"]["files"]["exr"], "000003.exr")) as f:
        z = f.channels()["Z"].pixels
    assert z.dtype == np.float32
    np.testing.assert_array_equal(z, exported["depth"][3].astype(np.float32))


def test_mp4_has_every_frame_at_the_input_rate_and_near_is_warm(exported):
    import av

    with av.open(exported["rec"]["files"]["mp4"]) as c:
        stream = c.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(stream)]
        rate = float(stream.average_rate)
    z = np.load(exported["rec"]["files"]["npz"])
    assert len(frames) == SMALL["frames"] and abs(rate - float(z["fps"])) < 1e-3
    H, W = exported["depth"].shape[1:]
    f0 = frames[0].astype(int)
    assert np.abs(f0[:H, :W] - exported["frames"][0].astype(int)).mean() < 12  # the RGB on the left
    panel = f0[:H, W + 2:2 * W + 2]
    side = json.load(open(exported["rec"]["files"]["mp4"] + ".json"))
    assert "near = warm" in side["colour_map"] and side["values"] == "relative"
    from depthsync_tasks.outputs.visualize import colorize

    d = exported["depth"][0]
    want = colorize(d, invert=True, vmin=side["vmin"], vmax=side["vmax"], cmap="turbo").astype(int)
    flipped = colorize(d, invert=False, vmin=side["vmin"], vmax=side["vmax"], cmap="turbo").astype(int)
    err, err_flipped = np.abs(panel - want).mean(), np.abs(panel - flipped).mean()
    assert err < 25 and err < 0.5 * err_flipped, (err, err_flipped)


def test_ply_points_reproject_to_the_stored_depth(exported):
    from plyfile import PlyData

    folder = exported["rec"]["files"]["ply"]
    K = exported["K"]
    ply = PlyData.read(os.path.join(folder, "000002.ply"))
    v = ply["vertex"]
    x, y, z = (np.asarray(v[k], np.float64) for k in ("x", "y", "z"))
    u = np.round(x / z * K[0, 0] + K[0, 2]).astype(int)
    r = np.round(y / z * K[1, 1] + K[1, 2]).astype(int)
    np.testing.assert_allclose(z, exported["depth"][2][r, u], rtol=1e-5)
    assert len(z) == exported["depth"][2].size and np.asarray(v["red"]).dtype == np.uint8
    fused = PlyData.read(os.path.join(folder, "fused.ply"))
    assert 0 < fused["vertex"].count <= 3 * exported["depth"][0].size
    assert np.loadtxt(os.path.join(folder, "poses.txt")).shape == (SMALL["frames"], 16)


def test_cameras_hold_the_ply_exports_camera_path_and_the_ground_truths_when_metric(exported, tmp_path):
    folder = exported["rec"]["files"]["cameras"]
    doc = json.loads(open(os.path.join(folder, "cameras.json")).read())
    poses = np.array([f["camera_to_world"] for f in doc["frames"]])
    # one camera path for both exports, at the depth's relative scale
    np.testing.assert_allclose(poses.reshape(-1, 16),
                               np.loadtxt(os.path.join(exported["rec"]["files"]["ply"], "poses.txt")),
                               rtol=1e-6, atol=1e-7)
    assert doc["poses"].startswith("PnP-RANSAC chain") and doc["translation_units"].endswith("relative units")
    np.testing.assert_array_equal(doc["intrinsics"], exported["K"])
    assert (doc["height"], doc["width"]) == exported["depth"].shape[1:]
    for name in ("trajectory_tum.txt", "colmap/cameras.txt", "colmap/images.txt", "colmap/points3D.txt"):
        assert os.path.getsize(os.path.join(folder, name)) > 0
    # metric depth of an input with poses: its ground-truth camera path, in metres
    rec = E.export(exported["store"], ["cameras"], str(tmp_path), output_resolution="processing", align_to_gt=True)[0]
    doc = json.loads(open(os.path.join(rec["files"]["cameras"], "cameras.json")).read())
    v = DepthStore.open(exported["store"], mode="r").video(exported["video"])
    (dk,) = v.children("decoded")
    gt = v.read(f"decoded/{dk}/gt/poses")
    np.testing.assert_allclose([f["camera_to_world"] for f in doc["frames"]], gt, atol=1e-12)
    assert doc["poses"] == "ground-truth poses" and doc["translation_units"] == "metres"


def test_upsampling_is_cached_under_its_own_key(stitched_store, tmp_path):
    rec = E.export(stitched_store["store"], ["npz"], str(tmp_path), output_resolution=(128, 128))[0]
    z = np.load(rec["files"]["npz"])
    assert (z["depth"].shape == (SMALL["frames"], 128, 128)
            and z["intrinsics"][0, 0] == pytest.approx(2 * stitched_store["K"][0, 0]))
    v = DepthStore.open(stitched_store["store"]).video(stitched_store["video"])
    (key,) = v.children("upsampled")
    first = v.record(f"upsampled/{key}")
    assert first is not None and first["resolution"] == [128, 128]
    again = upsampling.upsample.fn(stitched_store["store"], stitched_store["video"], rec["stitched"], (128, 128))
    assert again["cached"] and v.record(f"upsampled/{key}")["completed_at"] == first["completed_at"]


def test_align_to_gt_and_anchors_give_metric_depth(stitched_store, tmp_path):
    gt = stitched_store["gt"]
    rec = E.export(stitched_store["store"], ["npz"], str(tmp_path / "a"), output_resolution="processing",
                   align_to_gt=True)[0]
    z = np.load(rec["files"]["npz"])
    meta = json.loads(str(z["meta"]))
    assert meta["values"] == "metric" and "evaluation only" in meta["meaning"] and meta["units"] == "metres"
    ok = gt > 0
    assert np.median(np.abs(z["depth"][ok] - gt[ok]) / gt[ok]) < 0.5
    # anchors: pixels of the input (64x64 here) with the GT depth, plus gross outliers
    rng = np.random.default_rng(0)
    t, yy, xx = rng.integers(0, SMALL["frames"], 200), rng.integers(0, 64, 200), rng.integers(0, 64, 200)
    depth = gt[t, yy, xx].copy()
    depth[:20] *= 5.0
    rows = np.stack([t, xx, yy, depth], -1)[gt[t, yy, xx] > 0]
    np.savetxt(tmp_path / "anchors.txt", rows, header="frame x y depth")
    rec2 = E.export(stitched_store["store"], ["npz"], str(tmp_path / "b"), output_resolution="processing",
                    anchors=str(tmp_path / "anchors.txt"))[0]
    z2 = np.load(rec2["files"]["npz"])
    meta2 = json.loads(str(z2["meta"]))
    assert meta2["values"] == "metric" and "anchors" in meta2["meaning"]
    assert meta2["conversion"]["inliers"] < meta2["conversion"]["anchors"]  # the outliers were left out


def test_fit_anchors_recovers_scale_and_shift_despite_outliers():
    from depthsync_tasks.outputs.exports import fit_anchors

    rng = np.random.default_rng(1)
    disp = rng.uniform(0.2, 1.0, 300)
    depth = 1.0 / (0.7 * disp + 0.05)
    depth[:60] = rng.uniform(0.5, 20, 60)
    r = fit_anchors(disp, depth)
    # outliers that happen to lie within 10 % of the line count as inliers: close, not exact
    assert r["scale"] == pytest.approx(0.7, rel=0.02) and r["shift"] == pytest.approx(0.05, abs=0.01)
    assert r["inliers"] < 300 - 40


def _files(folder):
    return sorted(os.listdir(folder)) if os.path.isdir(folder) else []


def test_bad_requests_end_in_one_error_and_write_nothing(stitched_store, decoded_store, tmp_path):
    out = tmp_path / "out"
    store = stitched_store["store"]
    cases = [
        (dict(store_url=store, formats=["gif"], out=str(out)), "format 'gif'"),
        (dict(store_url=store, formats=["npz"], out=str(out), video="nosuch"), "no video 'nosuch'"),
        (dict(store_url=decoded_store["store"], formats=["npz"], out=str(out)), "no finished stitched result"),
        (dict(store_url=str(tmp_path / "nostore.zarr"), formats=["npz"], out=str(out)), "no such folder"),
    ]
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    cases.append((dict(store_url=store, formats=["npz"], out=str(blocker / "sub")), "cannot be written"))
    for kwargs, text in cases:
        with pytest.raises(ExportError, match=text) as exc:
            E.export(output_resolution="processing", **kwargs)
        assert "\n" not in str(exc.value)
        assert _files(out) == []


def test_an_interrupted_export_leaves_nothing_under_the_final_names(stitched_store, tmp_path, monkeypatch):
    from depthsync_tasks.outputs import exports as X

    calls = {"n": 0}
    real = X.frame_points

    def failing(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("disk full")
        return real(*a, **k)

    monkeypatch.setattr(X, "frame_points", failing)
    with pytest.raises(RuntimeError, match="disk full"):
        E.export(stitched_store["store"], ["npz", "ply"], str(tmp_path), output_resolution="processing")
    names = _files(tmp_path)
    assert names == [f"{stitched_store['video']}_depth.npz"], names  # npz finished, no ply folder, no temporaries


def test_export_command_writes_files_and_bad_requests_exit_2_with_one_line(stitched_store, tmp_path, capsys):
    from depthsync_flows.cli import main

    out = tmp_path / "cli"
    assert main(["export", stitched_store["store"], "--format", "npz", "--out", str(out),
                 "--output-resolution", "processing"]) == 0
    assert "relative depth at 64x64" in capsys.readouterr().out
    assert os.path.isfile(out / f"{stitched_store['video']}_depth.npz")
    for argv, text in ((["--format", "gif"], "format 'gif'"),
                       (["--format", "npz", "--video", "nosuch"], "no video 'nosuch'")):
        assert main(["export", stitched_store["store"], *argv, "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and text in err[0] and err[0].startswith("depthsync: error:")
        assert not (tmp_path / "bad").exists() or os.listdir(tmp_path / "bad") == []


def test_exporting_every_video_passes_over_one_without_a_finished_result(
        stitched_store, scene_folder, tmp_path, capsys):
    """A collection's store where one video's run failed: exporting every video writes the finished ones and
    names the other (a note on stderr, exit status 0); asked for by name, that video is an error."""
    from depthsync_flows.cli import main

    store = tmp_path / "store.zarr"
    shutil.copytree(stitched_store["store"], store)
    DepthStore.open(store).claim_video("failed", str(scene_folder) + "-gone")
    recs = E.export(str(store), ["npz"], str(tmp_path / "out"), output_resolution="processing")
    done = {r["video"]: r for r in recs}
    assert set(done) == {stitched_store["video"], "failed"}
    assert "no finished stitched result" in done["failed"]["skipped"] and done["failed"]["files"] == {}
    assert _files(tmp_path / "out") == [f"{stitched_store['video']}_depth.npz"]
    with pytest.raises(ExportError, match="'failed'.*no finished stitched result"):
        E.export(str(store), ["npz"], str(tmp_path / "named"), video="failed", output_resolution="processing")
    assert main(["export", str(store), "--format", "npz", "--out", str(tmp_path / "cli"),
                 "--output-resolution", "processing"]) == 0
    cap = capsys.readouterr()
    assert "depthsync: note: video failed not exported" in cap.err and "relative depth at 64x64" in cap.out
