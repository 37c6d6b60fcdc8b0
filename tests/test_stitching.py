"""Streamed stitching (``depthsync_tasks.method.stitching``, issue #11 part 1): the pieces equal
``stitch_windows``' one decode bit for bit (frame-wise decoders, a temporal decoder in chunks,
the identity latent space of regression models), the windows are read once each, in order, and
no more than two are alive at a time; the stitch task writes the same arrays and record as the
one-shot code it replaced."""
from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest
import torch

from depthsync_tasks.method.sampler import WindowResult
from depthsync_tasks.method.stitching import stitch_windows
from depthsync_tasks.method.stitching import decode_granule, iter_stitched, stitch_in_pieces

torch.set_num_threads(1)

#: unequal overlaps (2, 4, 1, 0: the last two touch), a window overlapping the one two before it,
#: a short last window, and a single window
WINDOW_PLANS = {
    "unequal": [(0, 7), (5, 12), (8, 15), (14, 17), (17, 21)],
    "reaching-back": [(0, 10), (2, 12), (4, 14), (9, 15)],
    "planned": [(0, 8), (6, 14), (12, 16)],
    "single": [(0, 6)],
}


def _results(windows, latent_shape, make=None, seed=0) -> list[WindowResult]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for s, e in windows:
        lat = make(e - s, g) if make else torch.randn((e - s, *latent_shape), generator=g)
        # contiguous, as read from the store (the toy VAE's encode may give channels_last, which
        # its convolutions round differently)
        out.append(WindowResult(latents=lat.float().contiguous(), values=torch.empty(0)))
    return out


def _assert_pieces_equal_reference(model, results, windows, granule=None):
    ref = stitch_windows(model, results, windows)
    pieces = list(iter_stitched(model, results.__getitem__, windows, granule=granule))
    # consecutive pieces from 0 to T
    assert pieces[0][0] == 0 and pieces[-1][1] == windows[-1][1]
    assert all(a[1] == b[0] for a, b in zip(pieces[:-1], pieces[1:]))
    assert all(v.shape[0] == b - a for a, b, v in pieces)
    got = torch.cat([v for _, _, v in pieces])
    assert got.dtype == ref.dtype == torch.float32 and got.shape == ref.shape
    assert torch.equal(got, ref), f"max difference {float((got - ref).abs().max())}"
    return pieces


# ---------------------------------------------------------------------- models
@pytest.fixture(scope="module")
def small():
    from depthsync_plugins.builtin.small import SmallDepthModel

    return SmallDepthModel(precision="fp32")  # the shipped depthsync-small (decode: pixel shuffle)


@pytest.fixture(scope="module")
def toy_svd():
    from depthsync_plugins.builtin.svd import ToySVDDepthModel

    return ToySVDDepthModel(seed=0, decode_chunk_size=3)  # SVD's temporal decoder, chunks of 3


class _ChunkMixer:
    """A DepthCrafter-style decoder in miniature: chunks of ``decode_chunk_size`` frames from
    frame 0, each frame's value mixed with its chunk's mean (any misaligned cut shows)."""

    name, version, output_space, invariance = "chunk-mixer", "1", "disparity", "affine"
    latent_channels, latent_scale = 2, 1

    def __init__(self, n: int):
        self.decode_chunk_size = n

    def decode(self, latents):
        n = self.decode_chunk_size
        out = []
        for i in range(0, len(latents), n):
            c = latents[i:i + n].mean(dim=1)  # [t,h,w]
            out.append(c + 0.5 * c.mean(dim=0, keepdim=True))
        return torch.cat(out)


class _Regression:
    """A per-frame regression model (no schedule): its latents are the values ``[T,1,H,W]``."""

    name, version, output_space, invariance = "toy-regression", "1", "depth", "affine"
    resolution_multiple, default_resolution, schedule = 1, (8, 8), None
    latent_channels, latent_scale = 1, 1

    def predict(self, rgb):
        return rgb.mean(dim=1)


# ---------------------------------------------------------------------- equality
@pytest.mark.parametrize("plan", sorted(WINDOW_PLANS))
def test_small_model_pieces_equal_stitch_windows(small, plan):
    windows = WINDOW_PLANS[plan]
    assert decode_granule(small) == 1
    results = _results(windows, (small.latent_channels, 2, 3))
    pieces = _assert_pieces_equal_reference(small, results, windows)
    # frame-wise: one piece per window, each as soon as the next window's start makes it final
    assert [b for _, b, _ in pieces] == [w[0] for w in windows[1:]] + [windows[-1][1]]


@pytest.mark.parametrize("plan", sorted(WINDOW_PLANS))
def test_toy_svd_temporal_decoder_in_its_chunks_equals_stitch_windows(toy_svd, plan):
    windows = WINDOW_PLANS[plan]
    assert decode_granule(toy_svd) == 3

    def make(t, g):  # latents of plausible disparity, so the toy VAE sees its own kind of input
        return toy_svd.encode(torch.rand((t, 32, 32), generator=g) * 0.8 + 0.2)

    results = _results(windows, None, make=make)
    pieces = _assert_pieces_equal_reference(toy_svd, results, windows)
    assert all(a % 3 == 0 for a, _, _ in pieces)


def test_chunked_decoder_needs_its_chunks():
    windows = WINDOW_PLANS["unequal"]
    for n in (1, 2, 3, 4, 8, 32):
        model = _ChunkMixer(n)
        results = _results(windows, (2, 3, 4), seed=n)
        pieces = _assert_pieces_equal_reference(model, results, windows)
        assert all(a % n == 0 for a, _, _ in pieces)
    # cut on frame boundaries that are not the model's chunks, the result is not the same
    model = _ChunkMixer(4)
    results = _results(windows, (2, 3, 4))
    cut = torch.cat([v for _, _, v in iter_stitched(model, results.__getitem__, windows, granule=1)])
    assert not torch.allclose(cut, stitch_windows(model, results, windows))


@pytest.mark.parametrize("plan", sorted(WINDOW_PLANS))
def test_regression_identity_latents_equal_stitch_windows(plan):
    model = _Regression()
    from depthsync_tasks.protocols import is_regression

    assert is_regression(model) and decode_granule(model) == 1
    windows = WINDOW_PLANS[plan]
    results = _results(windows, (1, 5, 6))
    _assert_pieces_equal_reference(model, results, windows)
    # the identity space: the stitched values are the blended values themselves
    out = stitch_in_pieces(model, results.__getitem__, windows)
    first = windows[1][0] if len(windows) > 1 else windows[0][1]  # frames of window 0 alone
    assert torch.equal(out[:first], results[0].latents[:first, 0])


def test_a_stated_batch_size_is_kept_and_bad_chunks_are_refused():
    class Batched:
        name, batch_size = "batched", 5

    assert decode_granule(Batched()) == 5
    with pytest.raises(ValueError, match="decode_chunk_size"):
        decode_granule(_ChunkMixer(0))
    with pytest.raises(ValueError, match="has 3 frames but its result has 4"):
        list(iter_stitched(_ChunkMixer(2), lambda i: torch.zeros(4, 2, 1, 1), [(0, 3)]))


# ---------------------------------------------------------------------- memory
def test_windows_are_read_once_in_order_and_at_most_two_are_alive():
    windows = WINDOW_PLANS["unequal"]
    model = _ChunkMixer(2)
    made = _results(windows, (2, 3, 4))
    calls: list[int] = []
    alive: list[weakref.ref] = []

    def read(i):
        gc.collect()
        others = [k for k, ref in enumerate(alive) if ref() is not None]
        assert len(others) <= 1 and all(k == i - 1 for k in others), f"reading window {i}, still alive: {others}"
        calls.append(i)
        r = WindowResult(latents=made[i].latents.clone(), values=torch.empty(0))
        alive.append(weakref.ref(r))
        return r

    reads_at_piece = []
    longest_tail = 0
    for a, b, v in iter_stitched(model, read, windows):
        reads_at_piece.append((b, len(calls)))
        longest_tail = max(longest_tail, b - a)
    assert calls == list(range(len(windows)))
    # each piece comes out before the window after the one that made it final is read
    for b, n in reads_at_piece:
        finishing = next(k for k, (s, _) in enumerate(windows[1:] + [(windows[-1][1], None)]) if s >= b)
        assert n == finishing + 1, (b, n)
    assert longest_tail <= max(e - s for s, e in windows) + 2


# ---------------------------------------------------------------------- depth conversion in pieces
def test_depth_from_disparity_in_pieces_with_the_global_maximum():
    from depthsync_tasks.geometry.alignment import depth_from_disparity

    disp = np.random.default_rng(0).random((9, 4, 5), dtype=np.float32) * 2 - 0.3
    whole = depth_from_disparity(disp, shift=0.05, min_disparity=0.1)
    gmax = max(float(disp[a:a + 4].max()) for a in range(0, 9, 4))
    pieces = np.concatenate([depth_from_disparity(disp[a:a + 4], 0.05, 0.1, max_disparity=gmax)
                             for a in range(0, 9, 4)])
    assert pieces.dtype == whole.dtype == np.float32 and np.array_equal(pieces, whole)
    t = torch.from_numpy(disp)
    tw = depth_from_disparity(t, 0.05, 0.1)
    tp = torch.cat([depth_from_disparity(t[a:a + 4], 0.05, 0.1, max_disparity=gmax) for a in range(0, 9, 4)])
    assert torch.equal(tp, tw)
    with pytest.raises(ValueError, match="positive maximum"):
        depth_from_disparity(disp, max_disparity=float("nan"))
    with pytest.raises(ValueError, match="positive maximum"):
        depth_from_disparity(t, max_disparity=0.0)


# ---------------------------------------------------------------------- the stitch task
def _old_stitch(v, s, model, windows_set, windows, frames_ref, path, k):
    """The stitch task's body before streaming (one read, one decode, one write_group)."""
    from depthsync_flows.tasks.store import made_from, provenance
    from depthsync_storage import layout

    from depthsync_tasks.geometry.alignment import depth_from_disparity

    cfg = s.method()
    wpath = f"{layout.WINDOWS}/{windows_set}"
    results = [WindowResult(latents=torch.from_numpy(v.read(f"{wpath}/{layout.window_name(i)}/latents")),
                            values=torch.empty(0)) for i in range(len(windows))]
    values = stitch_windows(model, results, [tuple(w) for w in windows]).detach().float().cpu().numpy()
    attrs = {**provenance("stitch", s, ("model",), cfg.window_hash()), "windows": [list(w) for w in windows],
             "windows_set": windows_set, "space": model.output_space, "invariance": model.invariance,
             "decode": frames_ref.get("path")}
    shift, min_disp = cfg.geometry.disparity_shift, cfg.geometry.min_disparity
    depth = np.asarray(depth_from_disparity(values, shift=shift, min_disparity=min_disp), np.float32)
    conversion = {
        "function": "depthsync_tasks.geometry.alignment.depth_from_disparity",
        "formula": "depth = 1 / max(disparity + shift, min_disparity * max(disparity))",
        "shift": shift, "min_disparity": min_disp, "max_over": "all frames of the video",
    }
    array_attrs = {
        "disparity": {"units": "relative disparity (model space)", "space": "disparity",
                      "invariance": model.invariance},
        "depth": {"units": "relative depth (1 / disparity units)", "space": "depth",
                  "invariance": "affine in disparity: depth up to the unknown disparity shift (taken as 'shift') "
                                "and a scale",
                  "conversion": conversion},
    }
    v.write_group(path, {"disparity": values, "depth": depth}, cache_key=k, attrs={**attrs, "conversion": conversion},
                  array_attrs=array_attrs, requires=made_from(frames_ref))


#: what differs between two writes of one result: the writer's token and the time
_VOLATILE = {"writer", "completed_at"}


@pytest.mark.parametrize("model_name", ["toy-svd", "depthsync-small"])
def test_stitch_task_writes_what_the_one_shot_stitch_wrote(store_copy, model_name):
    from depthsync_flows import components, tasks
    from depthsync_flows.settings import RunSettings
    from depthsync_storage import DepthStore, layout

    d = store_copy
    settings = dict(d["settings"], model={"kind": "model", "name": model_name, "options": {}})
    s = RunSettings.from_dict(settings)
    model = components.load(s.spec("model"))
    windows = [tuple(w) for w in d["windows"]]
    v = DepthStore.open(d["store"]).video(d["video_id"])
    H, W = d["frames"]["height"], d["frames"]["width"]
    wset = f"test-{model_name}"
    g = torch.Generator().manual_seed(3)
    for i, (a, b) in enumerate(windows):  # windows of plausible latents, written as the window task does
        lat = model.encode(torch.rand((b - a, H, W), generator=g) * 0.8 + 0.2).float().numpy()
        v.write_group(f"{layout.WINDOWS}/{wset}/{layout.window_name(i)}",
                      {"latents": lat, "values": np.zeros((b - a, H, W), np.float32)},
                      cache_key=f"w{i}", attrs={"start": a, "end": b})
    st = tasks.stitch.fn(settings, d["video_id"], wset, [list(w) for w in windows], "last-key", d["frames"])
    assert not st["cached"] and st["space"] == "disparity"
    _old_stitch(v, s, model, wset, windows, d["frames"], f"{layout.STITCHED}/old", st["key"])
    new, old = v.record(st["path"]), v.record(f"{layout.STITCHED}/old")
    assert new is not None and old is not None
    assert {k: x for k, x in new.items() if k not in _VOLATILE} == {k: x for k, x in old.items() if k not in _VOLATILE}
    for name in ("disparity", "depth"):
        a, b = v.read(f"{st['path']}/{name}"), v.read(f"{layout.STITCHED}/old/{name}")
        assert a.dtype == b.dtype == np.float32 and np.array_equal(a, b), name
        na, nb = v.read_attrs(f"{st['path']}/{name}"), v.read_attrs(f"{layout.STITCHED}/old/{name}")
        # the same attributes as write_group's arrays (the group's record speaks for them)
        assert {k: x for k, x in na.items() if k != "writer"} == {k: x for k, x in nb.items() if k != "writer"}
        assert na["writer"] == new["writer"] and "complete" not in na
    # answered from the store the second time
    assert tasks.stitch.fn(settings, d["video_id"], wset, [list(w) for w in windows], "last-key", d["frames"])["cached"]


def test_a_stitch_killed_half_way_leaves_no_record(store_copy, monkeypatch):
    from depthsync_flows import tasks
    from depthsync_storage import DepthStore, layout

    import depthsync_tasks.method.stitching as stitching

    d = store_copy
    windows = [tuple(w) for w in d["windows"]]
    v = DepthStore.open(d["store"]).video(d["video_id"])
    H, W = d["frames"]["height"], d["frames"]["width"]
    for i, (a, b) in enumerate(windows):
        v.write_group(f"{layout.WINDOWS}/k/{layout.window_name(i)}",
                      {"latents": np.zeros((b - a, 4, H // 8, W // 8), np.float32)}, cache_key=f"w{i}")
    real = stitching.iter_stitched

    def dies(*args, **kw):
        it = real(*args, **kw)
        yield next(it)
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(stitching, "iter_stitched", dies)
    with pytest.raises(KeyboardInterrupt):
        tasks.stitch.fn(d["settings"], d["video_id"], "k", [list(w) for w in windows], "last", d["frames"])
    keys = v.children(layout.STITCHED)
    assert keys and all(v.record(f"{layout.STITCHED}/{k}") is None for k in keys)
