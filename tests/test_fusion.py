"""``stitch.scale_fusion``: the chain's window scales fused with the model's (``depthsync_tasks.method.fusion``)
and its use in the stitch task."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from depthsync_tasks.method.fusion import fuse_log_scales, model_scale, rescale, window_corrections


def test_the_smoother_spans_the_chain_and_the_model():
    y = np.array([0.3, -0.2, 0.5, 0.1, -0.4])
    q = np.ones(5)
    for order in (1, 2):
        assert np.allclose(fuse_log_scales(y, q, 0.0, order), y)  # no stiffness: the model alone
        mid = fuse_log_scales(y, q, 2.0, order)
        # the normal equations hold: q (l - y) + stiffness D^T D l = 0, D the order-th difference
        D = np.diff(np.eye(5), n=order, axis=0)
        assert np.allclose(q * (mid - y) + 2.0 * D.T @ D @ mid, 0, atol=1e-9)
        assert np.all(np.abs(np.diff(mid)) < np.abs(np.diff(y)))  # smoother than the model
    # infinitely stiff: order 1 one correction for all (the mean), order 2 the least-squares line
    assert np.allclose(fuse_log_scales(y, q, 1e9, 1), y.mean(), atol=1e-6)
    t = np.arange(5.0)
    line = np.polyval(np.polyfit(t, y, 1), t)
    assert np.allclose(fuse_log_scales(y, q, 1e9, 2), line, atol=1e-5)
    # a steady drift costs order 2 nothing: it is followed exactly at any stiffness
    assert np.allclose(fuse_log_scales(0.1 * t, q, 1e6, 2), 0.1 * t, atol=1e-6)
    # a window without a measurement takes its value between its neighbours'
    gap = fuse_log_scales(np.array([0.0, 9.0, 1.0]), np.array([1.0, 0.0, 1.0]), 1.0, 1)
    assert 0 < gap[1] < 1 and np.isclose(gap[1], (gap[0] + gap[2]) / 2)
    assert np.all(fuse_log_scales(y, np.zeros(5), 3.0) == 0)
    # long chains: the banded solve agrees with a dense one
    rng = np.random.default_rng(2)
    yl, ql = rng.normal(size=300), (rng.uniform(size=300) > 0.2).astype(float)
    D = np.diff(np.eye(300), n=2, axis=0)
    dense = np.linalg.solve(np.diag(ql) + 50 * D.T @ D + 1e-9 * np.eye(300), ql * yl)
    assert np.allclose(fuse_log_scales(yl, ql, 50.0, 2), dense, atol=1e-8)
    with pytest.raises(ValueError, match="stiffness"):
        fuse_log_scales(y, q, -1.0)
    with pytest.raises(ValueError, match="order"):
        fuse_log_scales(y, q, 1.0, 3)
    with pytest.raises(ValueError, match="one length"):
        fuse_log_scales(y, q[:3], 1.0)


@pytest.mark.parametrize("order, stiffness, bias", [(1, 10.0, 0.0), (2, 1000.0, -0.03)])
def test_fusion_takes_the_wander_out_of_a_drifting_chain(order, stiffness, bias):
    """A chain whose scale random-walks (0.06 per window; with order 2 also a steady -0.03 per link, as the
    L-BFGS adjustment's) and a model whose per-window scale is off by 0.15 without adding up: the fused
    windows are nearer one scale than either."""
    rng = np.random.default_rng(0)
    n, shift = 40, 0.2
    chain = np.cumsum(rng.normal(bias, 0.06, n))  # log of each anchored window's scale against the truth
    model = rng.normal(0, 0.15, n)  # log of the model's own per-window scale against the truth
    truth = rng.uniform(0.2, 1.0, (n, 6, 8))
    records = []
    for w in range(n):
        values = np.exp(chain[w]) * truth[w] + shift  # anchored, about the video's shift
        raw = np.exp(model[w]) * truth[w] + shift
        records.append({"map": [1.0, shift], "model_scale": model_scale(values, raw, shift)})
    out = window_corrections(records, stiffness, order)
    assert out["shift"] == shift and all(out["used"])
    fused = chain + np.log(out["factors"])

    def spread(x):
        return float(np.std(x - x.mean()))

    assert spread(fused) < 0.7 * min(spread(chain), spread(model))
    # the factors keep the chain's units on average, and rescale does what they say
    assert np.isclose(np.mean(np.log(out["factors"])), 0, atol=1e-12)
    v = np.exp(chain[3]) * truth[3] + shift
    assert np.allclose(rescale(v, out["factors"][3], shift) - shift, out["factors"][3] * (v - shift))


def test_model_scale_and_the_records_it_needs():
    rng = np.random.default_rng(1)
    raw = rng.uniform(0.1, 1.0, (4, 5, 6))
    assert model_scale(raw, raw, 0.3) == pytest.approx(1.0)
    assert model_scale(0.5 * (raw - 0.3) + 0.3, raw, 0.3) == pytest.approx(2.0)
    assert np.isnan(model_scale(np.full((2, 2), 0.3), raw[0, :2, :2], 0.3))
    with pytest.raises(ValueError, match="window 1's record has no post.anchor.model_scale"):
        window_corrections([{"map": [1.0, 0.0], "model_scale": 1.0}, {"map": [1.0, 0.0]}], 10.0)
    # nothing anchored (no map): every factor 1; a window without a usable scale is left to its neighbours
    assert window_corrections([{"map": None, "model_scale": 1.0}] * 3, 10.0)["factors"] == [1.0] * 3
    out = window_corrections([{"map": None, "model_scale": 1.0}, {"map": [2.0, 0.1], "model_scale": None},
                              {"map": [2.0, 0.1], "model_scale": 1.5}], 10.0)
    assert out["used"] == [True, False, True] and out["shift"] == 0.1


def test_anchoring_records_the_model_scale():
    """A window left as predicted records 1; an anchored one the prediction against its output."""
    from types import SimpleNamespace

    from depthsync_tasks.method.anchoring import anchor_window
    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.protocols import Tracks

    post = get_preset("known-cameras").post
    values = torch.rand(4, 6, 8, dtype=torch.float64) * 0.5 + 0.2
    no_points = Tracks(points=torch.zeros(0, 4, 2, dtype=torch.float64), visible=torch.zeros(0, 4, dtype=torch.bool))
    poses = np.repeat(np.eye(4)[None], 4, 0)
    out, info = anchor_window(values, "disparity", no_points, None, poses, post, None)
    assert info["anchored"] is False and info["model_scale"] == 1.0 and out is values
    # a previous window's map: an anchored result about its shift
    prev = SimpleNamespace(values=values, info={"post": {"anchor": {"map": [0.5, 0.1], "anchored": True}}})
    out, info = anchor_window(values, "disparity", no_points, None, poses, post, prev)
    assert info["model_scale"] == 1.0 and info["map"] == [0.5, 0.1]


def test_fusion_needs_cameras_from_the_tracks():
    from depthsync_tasks.method.conflicts import config_conflict
    from depthsync_tasks.method.presets import get_preset

    assert config_conflict(get_preset("tracked-cameras").override({"stitch.scale_fusion": 1000})) is None
    assert get_preset("tracked-cameras").stitch.scale_fusion_order == 2
    why = config_conflict(get_preset("known-cameras").override({"stitch.scale_fusion": 10}))
    assert why and "stitch.scale_fusion=10" in why and "post.anchor_cameras='tracks'" in why


def test_the_stitch_task_applies_the_fusion_and_keys_it(store_copy):
    """The stitch with ``stitch.scale_fusion`` blends each window rescaled by its factor (the record says
    which), under a key of its own; without it the same windows stitch as before."""
    from depthsync_flows import components, tasks
    from depthsync_flows.settings import RunSettings
    from depthsync_storage import DepthStore, layout

    from depthsync_tasks.method.presets import get_preset
    from depthsync_tasks.method.fusion import window_corrections

    d = store_copy
    base = dict(d["settings"], model={"kind": "model", "name": "depthsync-small", "options": {}})
    model = components.load(RunSettings.from_dict(base).spec("model"))
    windows = [tuple(w) for w in d["windows"]]
    v = DepthStore.open(d["store"]).video(d["video_id"])
    H, W = d["frames"]["height"], d["frames"]["width"]
    shift = 0.05
    g = torch.Generator().manual_seed(5)
    records = []
    for i, (a, b) in enumerate(windows):  # the small model's latent space is exact
        vals = torch.rand((b - a, H, W), generator=g) * 0.6 + 0.2
        rec = {"map": [1.0, shift], "model_scale": 1.0 + 0.3 * i, "anchored": True}
        records.append(rec)
        v.write_group(f"{layout.WINDOWS}/f/{layout.window_name(i)}",
                      {"latents": model.encode(vals).float().numpy(), "values": vals.numpy()}, cache_key=f"w{i}",
                      attrs={"start": a, "end": b, "info": {"post": {"anchor": rec}}})
    cfg = get_preset("tracked-cameras").override({"window.size": d["settings"]["config"]["window"]["size"],
                                                  "window.overlap": d["settings"]["config"]["window"]["overlap"],
                                                  "stitch.scale_fusion": 1000.0})
    off = dict(base, config=cfg.override({"stitch.scale_fusion": 0.0}).to_dict())
    on = dict(base, config=cfg.to_dict())
    st_off = tasks.stitch.fn(off, d["video_id"], "f", [list(w) for w in windows], "last", d["frames"])
    st_on = tasks.stitch.fn(on, d["video_id"], "f", [list(w) for w in windows], "last", d["frames"])
    assert st_on["key"] != st_off["key"]
    rec = v.record(st_on["path"])
    want = window_corrections(records, 1000.0, 2)
    assert rec["scale_fusion"]["factors"] == pytest.approx(want["factors"])
    assert rec["scale_fusion"]["stiffness"] == 1000.0 and rec["scale_fusion"]["order"] == 2
    # another stiffness is another stitch of the same windows
    other = dict(base, config=cfg.override({"stitch.scale_fusion_order": 1}).to_dict())
    assert (tasks.stitch.fn(other, d["video_id"], "f", [list(w) for w in windows], "last", d["frames"])["key"]
            != st_on["key"])
    assert "scale_fusion" not in v.record(st_off["path"])
    a, b = v.read(f"{st_off['path']}/disparity"), v.read(f"{st_on['path']}/disparity")
    f0 = want["factors"][0]
    first_alone = windows[1][0]  # frames only window 0 covers
    assert np.allclose(b[:first_alone], f0 * (a[:first_alone] - shift) + shift, atol=1e-6)
    assert not np.allclose(a, b)
