"""`depthsync run TUM-folder --export mp4 --export npz --export ply`: the exports written after the
run (``depthsync_flows.export``), each opened with its own library (PyAV, numpy, plyfile) and
compared with the store; the summary names the files and says the depth is relative; the video
group's kind; eval's legend."""
from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest
from conftest import decoded, run_cli

from depthsync_flows import cli
from depthsync_storage import DepthStore

FRAMES, H, W = 10, 128, 128  # native size; processed at 64x64, exported at the native size


def _quat_xyzw(R):
    rvec, _ = cv2.Rodrigues(R)
    theta = float(np.linalg.norm(rvec))
    axis = rvec.ravel() / theta if theta > 0 else np.zeros(3)
    return np.r_[axis * np.sin(theta / 2), np.cos(theta / 2)]


def write_tum(folder, scene):
    """A synthetic scene in TUM RGB-D layout: rgb.txt, depth.txt, groundtruth.txt, rgb/, depth/."""
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for t in range(scene.num_frames):
        ts = 1000.0 + t / 30.0
        cv2.imwrite(str(folder / "rgb" / f"{ts:.6f}.png"), scene.rgb[t][..., ::-1])
        cv2.imwrite(str(folder / "depth" / f"{ts:.6f}.png"), np.round(scene.depth[t] * 5000).astype(np.uint16))
        rgb_lines.append(f"{ts:.6f} rgb/{ts:.6f}.png")
        depth_lines.append(f"{ts:.6f} depth/{ts:.6f}.png")
        gt_lines.append(f"{ts:.6f} " + " ".join(f"{v:.9f}" for v in (*scene.poses[t, :3, 3],
                                                                      *_quat_xyzw(scene.poses[t, :3, :3]))))
    (folder / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (folder / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    K = scene.intrinsics
    (folder / "intrinsics.txt").write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
    return folder


@pytest.fixture(scope="module")
def tum_run(tmp_path_factory, cli_env):
    from depthsync_tasks.inputs.synthetic import render_scene

    root = tmp_path_factory.mktemp("tumrun")
    folder = write_tum(root / "rgbd_dataset_synthetic", render_scene(seed=2, num_frames=FRAMES + 2, height=H, width=W))
    store = root / "tum.zarr"
    out = run_cli(["run", str(folder), "--max-frames", str(FRAMES), "--store", str(store), "--resolution", "64x64",
                   "--preset", "baseline", "--export", "mp4", "--export", "npz", "--export", "ply"], cli_env)
    assert out.returncode == 0, out.stderr[-3000:]
    v = DepthStore.open(store, mode="r").video("rgbd_dataset_synthetic")
    stitched = [k for k in v.children("stitched")][0]
    up = v.children("upsampled")
    return {"out": out, "store": str(store), "dir": root / "tum-exports", "v": v, "stitched": f"stitched/{stitched}",
            "upsampled": v.read(f"upsampled/{up[0]}/disparity") if up else None}


def test_summary_lists_the_written_files_and_says_relative(tum_run):
    stdout = tum_run["out"].stdout
    d = tum_run["dir"]
    for name in ("rgbd_dataset_synthetic_depth.mp4", "rgbd_dataset_synthetic_depth.npz", "rgbd_dataset_synthetic_ply"):
        assert os.path.exists(d / name) and str(d / name) in stdout, name
    assert "1 window," in stdout and "stored depth is relative (1/disparity units" in stdout
    assert f"exports: relative depth at {H}x{W}" in stdout
    assert tum_run["v"].attrs.get("kind") == "tum"  # the video group says what the input was
    # the default resolution of the small model is 96x128: a warning names both, once
    assert tum_run["out"].stderr.count("differs from 96x128") == 1


def test_npz_holds_the_upsampled_store_result(tum_run):
    z = np.load(tum_run["dir"] / "rgbd_dataset_synthetic_depth.npz")
    assert z["depth"].shape == (FRAMES, H, W) and z["depth"].dtype == np.float32
    up = tum_run["upsampled"]
    assert up is not None and up.shape == (FRAMES, H, W)
    np.testing.assert_array_equal(z["disparity"], up)  # the cached upsample task's array, as stored
    v = tum_run["v"]
    stored = v.read(f"{tum_run['stitched']}/disparity")  # [T,64,64] processing resolution
    area = np.stack([cv2.resize(d, (64, 64), interpolation=cv2.INTER_AREA) for d in z["disparity"]])
    # the same depth on a finer grid (the upsampler moves values near colour edges)
    assert np.corrcoef(area.ravel(), stored.ravel())[0, 1] > 0.9
    assert np.abs(area - stored).mean() < 0.2 * np.abs(stored).mean()
    meta = json.loads(str(z["meta"]))
    assert meta["values"] == "relative" and meta["resolution"] == [H, W]
    K64 = v.read(f"{decoded(v)}/intrinsics")
    np.testing.assert_allclose(z["intrinsics"][0, 0], K64[0, 0] * W / 64, rtol=1e-6)


def test_mp4_has_every_frame_at_the_native_height(tum_run):
    import av

    with av.open(str(tum_run["dir"] / "rgbd_dataset_synthetic_depth.mp4")) as c:
        stream = c.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(stream)]
        rate = float(stream.average_rate)
    assert len(frames) == FRAMES and abs(rate - 30.0) < 0.5
    assert frames[0].shape[0] == H and frames[0].shape[1] > 2 * W
    # the left panel is the input's RGB (at the native size here)
    rgb = tum_run["v"].read(f"{decoded(tum_run['v'])}/frames")
    left = cv2.resize(frames[3][:H, :W], (rgb.shape[2], rgb.shape[1]), interpolation=cv2.INTER_AREA).astype(int)
    assert np.abs(left - rgb[3].astype(int)).mean() < 12


def test_ply_points_reproject_to_the_exported_depth(tum_run):
    from plyfile import PlyData

    folder = tum_run["dir"] / "rgbd_dataset_synthetic_ply"
    z = np.load(tum_run["dir"] / "rgbd_dataset_synthetic_depth.npz")
    K = z["intrinsics"]
    vtx = PlyData.read(str(folder / "000004.ply"))["vertex"]
    x, y, d = (np.asarray(vtx[k], np.float64) for k in ("x", "y", "z"))
    u = np.round(x / d * K[0, 0] + K[0, 2]).astype(int)
    r = np.round(y / d * K[1, 1] + K[1, 2]).astype(int)
    # every pixel but those at the depth clamp (near-zero disparity), which clouds leave out
    far = json.loads(str(z["meta"]))["conversion"]["clamp_depth"]
    kept = z["depth"][4] < np.float32(far) * np.float32(1 - 1e-6)
    assert len(d) == int(kept.sum()) and kept.mean() > 0.5
    assert kept[r, u].all()
    np.testing.assert_allclose(d, z["depth"][4][r, u], rtol=1e-5)
    assert PlyData.read(str(folder / "fused.ply"))["vertex"].count > 0
    assert len([f for f in os.listdir(folder) if f.endswith(".ply") and f != "fused.ply"]) == FRAMES


def test_eval_table_has_a_legend_and_the_resolution(tum_run, capsys):
    assert cli.main(["eval", tum_run["store"]]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "MFC" in out[0] and "ATE" in out[0]
    legend = out[-1]
    for word in ("AbsRel", "d1", "/w: fitted per window", "MFC", "ATE", "RPE", "64x64"):
        assert word in legend, word


def test_bad_export_request_stops_before_the_run(tmp_path, cli_env, scene_folder):
    out = run_cli(["run", str(scene_folder), "--store", str(tmp_path / "s.zarr"), "--export", "gif"], cli_env)
    assert out.returncode == 2 and out.stderr.strip().splitlines() == [
        "depthsync: error: --export 'gif': expected one of mp4, npz, png16, exr, ply, cameras"]
    assert not (tmp_path / "s.zarr").exists() or not DepthStore.open(tmp_path / "s.zarr", mode="r").video_ids()
    out = run_cli(["run", str(scene_folder), "--store", str(tmp_path / "s.zarr"), "--align-to-gt"], cli_env)
    assert out.returncode == 2 and "--align-to-gt: only with --export F" in out.stderr


def test_every_positional_argument_has_help():
    import argparse

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    missing = [f"{name} {a.dest}" for name, p in sub.choices.items() for a in p._actions
               if not a.option_strings and not a.help]
    assert missing == []


def test_a_failing_export_keeps_the_runs_summary(tum_run, monkeypatch, capsys, tmp_path):
    """An export that fails after a run that worked: the run's summary is printed (stdout), then the
    export's one line (stderr), exit 2; the store's results stay for `depthsync export` to retry."""
    from depthsync_flows import export as E

    def broken(*args, **kwargs):
        raise E.ExportError("the disk is full")

    monkeypatch.setattr(E, "export", broken)
    folder = os.path.join(os.path.dirname(tum_run["store"]), "rgbd_dataset_synthetic")
    code = cli.main(["run", folder, "--max-frames", str(FRAMES), "--store", tum_run["store"], "--resolution", "64x64",
                     "--preset", "baseline", "--export", "npz", "--export-dir", str(tmp_path / "out"), "--quiet"])
    out, err = capsys.readouterr()
    assert code == 2
    assert out.startswith("video rgbd_dataset_synthetic: 10 frames") and "stitched depth:" in out
    assert err.strip().splitlines()[-1] == ("depthsync: error: the disk is full (the run's results are in the store; "
                                            "`depthsync export` retries the export)")
