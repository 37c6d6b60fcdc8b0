"""Exports and the upsample task with memory flat in video length (``depthsync_flows.export``,
``depthsync_tasks.outputs.exports``): every format is the same file whatever the chunk size, the
same values as the in-memory export (``np.percentile`` colour range, ``depth_from_disparity``,
``np.savez_compressed`` members, the fused cloud of all points at once), the upsample task equals
one call of the filter on the whole video bit for bit, and the peak traced allocation of an export
does not grow with the number of frames. Stores are made here with ``DepthStore`` directly, laid out
as the decode and stitch tasks write them (``decoded/<key>/...``, ``stitched/<key>`` naming its
``decode``)."""
from __future__ import annotations

import json
import os
import time
import tracemalloc
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from depthsync_flows import export as E
from depthsync_flows import export_values as EV
from depthsync_flows.export_request import FORMATS
from depthsync_flows.tasks import upsampling
from depthsync_storage import DepthStore
from depthsync_tasks.outputs import exports as X

VIDEO = "clip"
DK, SK = "d" * 16, "s" * 16


# ---------------------------------------------------------------------- stores made here
def _scene(T: int, H: int, W: int, seed: int = 0):
    """Smooth frames with texture, a disparity that follows them, GT depth near its inverse, poses."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    t = np.arange(T)[:, None, None]
    base = 0.6 + 0.3 * np.sin(xx / W * 3.0 + t * 0.05) * np.cos(yy / H * 2.0)  # [T,H,W]
    disp = (base + 0.02 * rng.standard_normal((T, H, W))).astype(np.float32)
    gt = (1.0 / (0.4 * base + 0.1)).astype(np.float32)
    gt[:, :2, :3] = 0.0  # invalid GT pixels
    tex = rng.integers(0, 256, (H // 4 + 1, W // 4 + 1, 3), dtype=np.uint8)
    tex = cv2.resize(tex, (W, H), interpolation=cv2.INTER_LINEAR)
    rgb = np.stack([np.roll(tex, i // 3, axis=1) for i in range(T)]).astype(np.uint8)
    poses = np.tile(np.eye(4), (T, 1, 1))
    poses[:, 0, 3] = np.linspace(0.0, 0.3, T)
    return disp, gt, rgb, poses


def make_store(root: Path, T: int, hw=(24, 32), native=None, seed: int = 0, times=None, edit=None) -> dict:
    """A store holding one decode (frames, intrinsics, gt/depth, gt/poses, and ``times`` as its
    ``timestamps`` when given) and one stitched result (disparity, depth) of a ``T``-frame video at
    the processing size ``hw``; with ``native`` ``(H, W)`` the input is a folder of PNG frames at that
    size (else the source is a path that does not exist: processing-resolution exports never read
    it). ``edit(disp, poses)`` changes the scene's arrays in place before they are stored."""
    h, w = hw
    disp, gt, rgb, poses = _scene(T, h, w, seed)
    if edit is not None:
        edit(disp, poses)
    src = str(root / "input")
    if native is not None:
        from depthsync_tasks.inputs import open_input

        os.makedirs(src, exist_ok=True)
        _, _, big, _ = _scene(T, *native, seed)
        for i, f in enumerate(big):
            cv2.imwrite(os.path.join(src, f"{i:06d}.png"), f[..., ::-1])
        rgb = open_input(src, resolution=(h, w)).frames  # what the decode stores
    store = DepthStore.open(root / "s.zarr")
    store.claim_video(VIDEO, src, "images")
    v = store.video(VIDEO)
    dec = f"decoded/{DK}"
    K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1]], np.float64)
    v.write_array(f"{dec}/intrinsics", K, cache_key=DK)
    v.write_array(f"{dec}/gt/depth", gt, cache_key=DK)
    v.write_array(f"{dec}/gt/poses", poses, cache_key=DK)
    if times is not None:
        v.write_array(f"{dec}/timestamps", np.asarray(times, np.float64), cache_key=DK)
    v.write_array(f"{dec}/frames", rgb, cache_key=DK, attrs={"source": src, "stride": 1, "max_frames": None,
                                                            "ref": {"fps": 24.0, "content": f"c{seed}"}})
    from depthsync_tasks.geometry.alignment import depth_from_disparity

    depth = np.asarray(depth_from_disparity(disp, shift=0.0, min_disparity=0.01), np.float32)
    conversion = {"formula": "depth = 1 / max(disparity + shift, min_disparity * max(disparity))", "shift": 0.0,
                  "min_disparity": 0.01}
    v.write_group(f"stitched/{SK}", {"disparity": disp, "depth": depth}, cache_key=SK,
                  attrs={"decode": dec, "space": "disparity", "conversion": conversion,
                         "config_json": json.dumps({"preset": "baseline"})},
                  requires={f"{dec}/frames": DK})
    return {"store": str(root / "s.zarr"), "disp": disp, "depth": depth, "gt": gt, "rgb": rgb, "K": K, "src": src,
            "poses": poses}


def _files(path: str) -> dict[str, bytes]:
    """Every file of an export (a file, or a folder of them) -> its bytes; an npz by its members
    (the zip's own timestamps are the time of writing)."""
    p = Path(path)
    if p.suffix == ".npz":
        with zipfile.ZipFile(p) as z:
            return {n: z.read(n) for n in z.namelist()}
    if p.is_file():
        return {p.name: p.read_bytes()}
    return {str(f.relative_to(p)): f.read_bytes() for f in sorted(p.rglob("*")) if f.is_file()}


def _export(store, out, monkeypatch, chunk, **kw):
    """Every format exported with ``EXPORT_CHUNK = chunk``: the record and each format's files; for
    the mp4 the frames handed to the encoder (x264 itself is not byte-repeatable: two runs of
    ``write_video`` on the same frames may give two files) and its side file."""
    from depthsync_tasks.outputs import visualize

    encoded = []
    real = visualize.VideoWriter.write
    monkeypatch.setattr(visualize.VideoWriter, "write", lambda self, f: (encoded.append(np.array(f)), real(self, f)))
    monkeypatch.setattr(EV, "EXPORT_CHUNK", chunk)
    rec = E.export(store, list(FORMATS), str(out), **kw)[0]
    files = {fmt: _files(path) for fmt, path in rec["files"].items()}
    files["mp4"] = {"frames": np.concatenate(encoded).tobytes(), **_files(rec["files"]["mp4"] + ".json")}
    return rec, files


# ---------------------------------------------------------------------- (1) chunk size
@pytest.mark.parametrize("case", ["relative", "align_to_gt", "anchors_gt", "anchors_file", "native"])
def test_every_format_is_the_same_whatever_the_chunk_size(case, tmp_path, monkeypatch):
    T = 11
    d = make_store(tmp_path, T, native=(48, 64) if case in ("native", "anchors_file") else None)
    kw = {"output_resolution": "native" if case == "native" else "processing"}
    if case == "align_to_gt":
        kw["align_to_gt"] = True
    elif case == "anchors_gt":
        kw["anchors"] = "gt"
    elif case == "anchors_file":
        pixels = ((10, 20), (40, 30), (60, 40))  # of the 48x64 input; its GT at half the size
        rows = [(t, x, y, float(d["gt"][t, y // 2, x // 2])) for t in range(0, T, 2) for x, y in pixels]
        np.savetxt(tmp_path / "anchors.txt", rows)
        kw["anchors"] = str(tmp_path / "anchors.txt")
    whole_rec, whole = _export(d["store"], tmp_path / "whole", monkeypatch, T, **kw)
    for chunk in (1, 3):
        rec, got = _export(d["store"], tmp_path / f"c{chunk}", monkeypatch, chunk, **kw)
        assert rec["values"] == whole_rec["values"] and set(got) == set(FORMATS)
        for fmt in FORMATS:
            assert list(got[fmt]) == list(whole[fmt]), (fmt, chunk)
            for name in whole[fmt]:
                assert got[fmt][name] == whole[fmt][name], (fmt, name, chunk)
    if case == "native":
        z = np.load(whole_rec["files"]["npz"])
        assert z["depth"].shape == (T, 48, 64)


# ---------------------------------------------------------------------- the in-memory export's values
def _old_voxel_subsample(points, colours, voxel):
    """``voxel_subsample`` before it took parts (one ``np.unique`` over all the points)."""
    idx = np.floor(points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(idx, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    pos, col = np.zeros((len(counts), 3)), np.zeros((len(counts), 3))
    np.add.at(pos, inverse, points)
    np.add.at(col, inverse, colours.astype(np.float64))
    return (pos / counts[:, None]).astype(np.float32), np.round(col / counts[:, None]).astype(np.uint8)


def test_streamed_export_has_the_values_of_the_in_memory_export(tmp_path, monkeypatch):
    from plyfile import PlyData

    from depthsync_tasks.geometry.alignment import depth_from_disparity

    T = 23
    d = make_store(tmp_path, T)
    monkeypatch.setattr(EV, "EXPORT_CHUNK", 4)
    rec = E.export(d["store"], list(FORMATS), str(tmp_path / "out"), output_resolution="processing",
                   ply_every=5)[0]
    depth = np.asarray(depth_from_disparity(d["disp"], shift=0.0, min_disparity=0.01), np.float32)  # all frames
    z = np.load(rec["files"]["npz"])
    np.testing.assert_array_equal(z["depth"], depth)
    np.testing.assert_array_equal(z["disparity"], d["disp"])
    with zipfile.ZipFile(rec["files"]["npz"]) as zf:
        names = zf.namelist()
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in zf.infolist())
    # np.savez's order, then the frames' times
    assert names == ["depth.npy", "intrinsics.npy", "fps.npy", "meta.npy", "disparity.npy", "timestamps.npy"]
    side = json.load(open(rec["files"]["mp4"] + ".json"))
    assert (side["vmin"], side["vmax"]) == X.robust_range(depth)  # np.percentile over all values
    png = json.load(open(os.path.join(rec["files"]["png16"], "depth.json")))
    assert png["scale"] == X.png16_scale(depth.astype(np.float64), False) and png["frames"] == T
    # the fused cloud: frames 0, 5, ... of all points at once, voxel 1 % of the median of all depths
    poses = np.loadtxt(os.path.join(rec["files"]["ply"], "poses.txt")).reshape(T, 4, 4)
    ok = depth[np.isfinite(depth) & (depth > 0)]
    voxel = float(np.median(ok)) * 0.01
    pts, cols = [], []
    for t in range(0, T, 5):
        p, c = X.frame_points(depth[t], d["rgb"][t], d["K"], 2)
        pts.append((p.astype(np.float64) @ poses[t][:3, :3].T + poses[t][:3, 3]).astype(np.float32))
        cols.append(c)
    want_p, want_c = _old_voxel_subsample(np.concatenate(pts), np.concatenate(cols), voxel)
    vtx = PlyData.read(os.path.join(rec["files"]["ply"], "fused.ply"))["vertex"]
    np.testing.assert_allclose(np.stack([vtx["x"], vtx["y"], vtx["z"]], -1), want_p, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.stack([vtx["red"], vtx["green"], vtx["blue"]], -1), want_c)
    assert f"voxel {voxel:.4g}" in str(PlyData.read(os.path.join(rec["files"]["ply"], "fused.ply")).comments)


def test_align_to_gt_is_the_global_fit_and_anchors_gt_draw_the_in_memory_pixels(tmp_path, monkeypatch):
    from depthsync_tasks.evaluation.alignment import align_disparity_global

    T = 13
    d = make_store(tmp_path, T)
    rec = E.export(d["store"], ["npz"], str(tmp_path / "a"), output_resolution="processing", align_to_gt=True)[0]
    meta = json.loads(str(np.load(rec["files"]["npz"])["meta"]))
    _, p = align_disparity_global(d["disp"], d["gt"], None, "disparity", None)
    assert meta["conversion"]["scale"] == pytest.approx(p["scale"], rel=1e-9)
    assert meta["conversion"]["shift"] == pytest.approx(p["shift"], rel=1e-9, abs=1e-12)
    assert meta["conversion"]["max_depth"] == p["max_depth"]
    # --anchors gt: the pixels np.argwhere + default_rng(0).permutation drew from the whole video
    gt, disp = d["gt"], d["disp"]
    idx = np.argwhere(np.isfinite(gt) & (gt > 0))
    idx = idx[np.random.default_rng(0).permutation(len(idx))[:EV.GT_ANCHORS]]
    read_gt, read_disp = (lambda a, b: gt[a:b]), (lambda a, b: disp[a:b])
    x, z = X.sample_valid(read_gt, read_disp, T, EV.GT_ANCHORS, EV.ANCHOR_EXACT_PIXELS, 3)
    np.testing.assert_array_equal(x, disp[tuple(idx.T)])
    np.testing.assert_array_equal(z, gt[tuple(idx.T)])
    # beyond the exact limit: another draw of distinct valid pixels, the same for any chunk size
    x2, z2 = X.sample_valid(read_gt, read_disp, T, 500, 10, 3)
    x3, z3 = X.sample_valid(read_gt, read_disp, T, 500, 10, 7)
    np.testing.assert_array_equal(x2, x3)
    assert len(x2) == 500 and (z2 > 0).all() and len(set(zip(x2.tolist(), z2.tolist()))) == 500
    rec = E.export(d["store"], ["npz"], str(tmp_path / "b"), output_resolution="processing", anchors="gt")[0]
    fitted = X.fit_anchors(disp[tuple(idx.T)], gt[tuple(idx.T)])
    conv = json.loads(str(np.load(rec["files"]["npz"])["meta"]))["conversion"]
    assert (conv["scale"], conv["shift"]) == (fitted["scale"], fitted["shift"])


# ---------------------------------------------------------------------- the upsample task
@pytest.mark.parametrize("chunk", [1, 3, 8, 64])
def test_upsample_task_equals_one_call_of_the_filter(chunk, tmp_path, monkeypatch):
    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.outputs.upsample import JBU_DEFAULTS, upsample_joint_bilateral

    T, hw = 10, (40, 56)
    d = make_store(tmp_path, T, hw=(20, 28), native=hw)
    monkeypatch.setattr(upsampling, "UPSAMPLE_CHUNK", chunk)
    ref = upsampling.upsample.fn(d["store"], VIDEO, f"stitched/{SK}", hw)
    v = DepthStore.open(d["store"]).video(VIDEO)
    got = v.read(f"{ref['path']}/disparity")
    p = {k: val for k, val in JBU_DEFAULTS.items() if k != "chunk"}
    want = upsample_joint_bilateral(d["disp"], open_input(d["src"], resolution=hw).frames[:T], **p)
    np.testing.assert_array_equal(got, want)
    assert ref["key"] == upsampling.upsample_key(f"stitched/{SK}", "c0", hw, p) and not ref["cached"]
    rec = v.record(ref["path"])
    assert rec["arrays"] == {"disparity": [T, *hw]} and rec["params"] == p and rec["resolution"] == list(hw)
    assert upsampling.upsample.fn(d["store"], VIDEO, f"stitched/{SK}", hw)["cached"]


def test_a_killed_upsample_leaves_nothing_that_looks_complete(tmp_path, monkeypatch):
    from depthsync_tasks.outputs import upsample as U

    d = make_store(tmp_path, 9, hw=(20, 28), native=(40, 56))
    calls = {"n": 0}
    real = U.upsample_joint_bilateral

    def dying(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(U, "upsample_joint_bilateral", dying)
    monkeypatch.setattr(upsampling, "UPSAMPLE_CHUNK", 4)
    with pytest.raises(KeyboardInterrupt):
        upsampling.upsample.fn(d["store"], VIDEO, f"stitched/{SK}", (40, 56))
    v = DepthStore.open(d["store"]).video(VIDEO)
    (k,) = v.children("upsampled")
    assert v.record(f"upsampled/{k}") is None and not v.is_complete(f"upsampled/{k}", k)
    monkeypatch.setattr(U, "upsample_joint_bilateral", real)
    assert not upsampling.upsample.fn(d["store"], VIDEO, f"stitched/{SK}", (40, 56))["cached"]  # computed again


# ---------------------------------------------------------------------- the parts, against numpy
def test_order_stats_give_np_percentile_and_np_median_exactly():
    rng = np.random.default_rng(3)
    for trial in range(200):
        n = int(rng.integers(1, 2000))
        kind = trial % 4
        v = (rng.lognormal(0, 2, n) if kind == 0 else rng.integers(1, 5, n) if kind == 1 else
             np.full(n, 3.5) if kind == 2 else rng.uniform(1e-30, 1e30, n)).astype(np.float32)
        v[rng.random(n) < 0.1] = np.nan
        v[rng.random(n) < 0.05] = 0.0
        v[rng.random(n) < 0.05] = -1.0
        v[rng.random(n) < 0.02] = np.inf
        parts = np.array_split(v, int(rng.integers(1, 7)))
        st = X.OrderStats()
        for part in parts:
            st.add(part)
        st.want(percentiles=(2.0, 98.0, 50.0, 37.5), median=True)
        for part in parts:
            st.refine(part)
        ok = v[np.isfinite(v) & (v > 0)]
        assert st.robust_range() == X.robust_range(v.astype(np.float64)), trial
        if ok.size:
            assert st.median() == np.median(ok), trial
            for q in (50.0, 37.5):
                assert st.percentile(q) == np.percentile(ok.astype(np.float64), q), (trial, q)
    empty = X.OrderStats()
    empty.add(np.array([np.nan, 0.0], np.float32))
    assert not empty.want(percentiles=(2.0, 98.0), median=True) and empty.robust_range() == (0.0, 1.0)


def test_voxel_grid_in_parts_is_the_cloud_of_all_points():
    rng = np.random.default_rng(4)
    pts = (rng.standard_normal((5000, 3)) * 2).astype(np.float32)
    cols = rng.integers(0, 256, (5000, 3), dtype=np.uint8)
    want = _old_voxel_subsample(pts, cols, 0.3)
    for batch in (1, 97, 1 << 21):
        grid = X.VoxelGrid(0.3, batch=batch)
        for a in range(0, 5000, 613):
            grid.add(pts[a:a + 613], cols[a:a + 613])
        got = grid.result()
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_array_equal(X.voxel_subsample(pts, cols, 0.3)[0], want[0])


def test_npz_in_chunks_has_the_members_of_np_savez_compressed(tmp_path):
    rng = np.random.default_rng(5)
    depth = rng.uniform(0.5, 4, (9, 7, 5)).astype(np.float32)
    K, meta = np.eye(3) * 2.0, {"values": "relative"}
    np.savez_compressed(tmp_path / "ref.npz", depth=depth, intrinsics=K, fps=np.float64(24.0),
                        meta=np.array(json.dumps(meta, sort_keys=True)), disparity=1 / depth)
    X.write_npz_frames(tmp_path / "got.npz", depth.shape, (depth[a:a + 2] for a in range(0, 9, 2)),
                       (1 / depth[a:a + 4] for a in range(0, 9, 4)), K, 24.0, meta)
    assert _files(str(tmp_path / "got.npz")) == _files(str(tmp_path / "ref.npz"))
    z = np.load(tmp_path / "got.npz")
    np.testing.assert_array_equal(z["depth"], depth)
    assert json.loads(str(z["meta"])) == meta and float(z["fps"]) == 24.0
    with pytest.raises(ValueError, match="8 frames written, expected 9"):
        X.write_npz_frames(tmp_path / "short.npz", depth.shape, [depth[:8]], None, K, 24.0, meta)
    assert not (tmp_path / "short.npz").exists() and sorted(os.listdir(tmp_path)) == ["got.npz", "ref.npz"]


def test_video_writer_in_parts_writes_the_file_of_write_video(tmp_path):
    import av

    from depthsync_tasks.outputs.visualize import VideoWriter, write_video

    frames = np.random.default_rng(6).integers(0, 256, (13, 21, 33, 3), dtype=np.uint8)  # odd size: padded
    write_video(frames, tmp_path / "a.mp4", fps=24.0)
    with VideoWriter(tmp_path / "b.mp4", fps=24.0) as out:
        for a in range(0, 13, 4):
            out.write(frames[a:a + 4])
    decoded = []
    for name in ("a.mp4", "b.mp4"):
        with av.open(str(tmp_path / name)) as c:
            stream = c.streams.video[0]
            decoded.append(np.stack([f.to_ndarray(format="rgb24") for f in c.decode(stream)]))
            assert abs(float(stream.average_rate) - 24.0) < 1e-6
    # the same frames encoded (x264's output is not byte-repeatable between runs, even of write_video)
    assert decoded[0].shape == decoded[1].shape == (13, 22, 34, 3)
    assert np.abs(decoded[0].astype(int) - decoded[1].astype(int)).mean() < 4
    with pytest.raises(ValueError, match="at least one frame"):
        with VideoWriter(tmp_path / "c.mp4", fps=24.0):
            pass


# ---------------------------------------------------------------------- (2) memory
def _peak(root: Path, T: int) -> tuple[int, float]:
    """Peak traced allocation (numpy reports its buffers to tracemalloc) of an npz + png16
    export at the processing resolution of a ``T``-frame store made before the trace."""
    root.mkdir()
    d = make_store(root, T, hw=(48, 64))
    tracemalloc.start()
    try:
        t0 = time.perf_counter()
        E.export(d["store"], ["npz", "png16"], str(root / "out"), output_resolution="processing")
        seconds = time.perf_counter() - t0
        return tracemalloc.get_traced_memory()[1], seconds
    finally:
        tracemalloc.stop()


def test_export_memory_is_flat_in_video_length(tmp_path):
    _peak(tmp_path / "warm", 20)  # first-call caches of numpy, zarr and OpenCV out of the figures
    p60, s60 = _peak(tmp_path / "t60", 60)
    p240, s240 = _peak(tmp_path / "t240", 240)
    whole = 240 * 48 * 64 * 4 * 2  # depth + disparity of the 240 frames, what the in-memory export held at least
    print(f"export npz+png16 tracemalloc peak: T=60 {p60 / 2**20:.2f} MiB ({s60:.2f}s), "
          f"T=240 {p240 / 2**20:.2f} MiB ({s240:.2f}s), ratio {p240 / p60:.3f}; "
          f"depth+disparity of T=240 {whole / 2**20:.2f} MiB")
    assert p240 <= 1.3 * p60
    assert p240 < 0.5 * whole
