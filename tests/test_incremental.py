"""Videos that grow (issue 41, part 1): a folder input gaining frames reruns only the new windows, the
re-planned last window and the stitch from the first changed window, and its result is that of a one-shot
run of the whole folder, bit for bit; an edited middle frame recomputes the windows from it on, and only
them. What was computed is counted from the store's records (each record's writer token)."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from benchmarks.common import grow_folder
from conftest import small_settings
from depthsync_flows.tasks import incremental
from depthsync_flows.video import run_video
from depthsync_storage import DepthStore, layout

#: windows of 8 frames, overlap 2: 12 frames (0,8)(6,12); 18: +(6,14)(12,18); 24: +(12,20)(18,24); 30: +(18,26)(24,30)
WINDOW, OVERLAP = 8, 2
STEPS = (12, 18, 24, 30)


@pytest.fixture(scope="module")
def full_scene(tmp_path_factory) -> Path:
    from depthsync_tasks.inputs.synthetic import render_scene

    path = tmp_path_factory.mktemp("grow") / "full"
    render_scene(seed=3, num_frames=STEPS[-1], height=64, width=64).write_folder(path)
    return path


def _settings(store: Path, preset: str):
    s = small_settings(store, preset=preset)
    cfg = s.method().override({"window.size": WINDOW, "window.overlap": OVERLAP})
    s.config = cfg.to_dict()
    return s


def _writers(store: Path, video: str) -> dict[str, str]:
    """Every complete window and tracks node of the video -> the writer token of its record."""
    v = DepthStore.open(store, mode="r").video(video)
    out = {}
    for group in (layout.WINDOWS, layout.TRACKS):
        for k in v.children(group):
            for w in v.children(f"{group}/{k}"):
                rec = v.record(f"{group}/{k}/{w}")
                if rec is not None:
                    out[f"{group}/{k}/{w}"] = rec["writer"]
    return out


def _written(before: dict[str, str], after: dict[str, str], group: str) -> list[int]:
    """The window indices of ``group`` whose node was written between the two snapshots."""
    return sorted(int(p.rsplit("/w", 1)[1]) for p, tok in after.items()
                  if p.startswith(group + "/") and before.get(p) != tok)


def _stitched(store: Path, result: dict) -> dict[str, np.ndarray]:
    v = DepthStore.open(store, mode="r").video(result["video"])
    return {n: v.read(f"{result['stitched']}/{n}") for n in ("disparity", "depth")}


def _equal(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    for name in a:
        assert a[name].shape == b[name].shape, name
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.mark.parametrize("preset", ["baseline", "lite"])  # lite: scale guidance reads the previous window
def test_appending_frames_in_three_steps_computes_only_the_new_work(full_scene, tmp_path, preset):
    folder, store = tmp_path / "capture", tmp_path / "grow.zarr"
    s = _settings(store, preset).to_dict()
    grow_folder(full_scene, folder, STEPS[0])
    r = run_video(str(folder), s, plain=True)
    assert r["windows"] == 2 and r["windows_reused"]["reused"] == 0
    before = _writers(store, r["video"])
    # step -> (windows reused, windows written, tracks written, stitched frames copied); the windows of before
    # end at 8, 14, 20, 26. The toy model decodes in chunks of 8 frames from frame 0 and the stitch copies whole
    # chunks before the first changed window's first frame (6, 12, 18): none, [0, 8), [0, 16)
    expect = {18: ([0], [1, 2], [1, 2], 0), 24: ([0, 1], [2, 3], [2, 3], 8), 30: ([0, 1, 2], [3, 4], [3, 4], 16)}
    for n in STEPS[1:]:
        grow_folder(full_scene, folder, n)
        r = run_video(str(folder), s, plain=True)
        after = _writers(store, r["video"])
        reused, windows, tracks, copied = expect[n]
        assert _written(before, after, layout.WINDOWS) == windows, n
        assert _written(before, after, layout.TRACKS) == tracks, n
        assert r["computed"].count("window") == len(windows) and r["cached"].count("window") == len(reused)
        assert r["windows_reused"] == {"reused": len(reused), "computed": {"re-planned": 1, "not in the store": 1},
                                       "incremental": True}
        v = DepthStore.open(store, mode="r").video(r["video"])
        used = v.read_attrs(r["stitched"]).get("reused")
        assert (used or {}).get("frames", 0) == copied, (n, used)
        assert not used or used["first_changed_window"] == len(reused)
        before = after
    grown = _stitched(store, r)
    one = run_video(str(full_scene), _settings(tmp_path / "one.zarr", preset).to_dict(), plain=True)
    assert one["windows"] == r["windows"] == 5
    _equal(grown, _stitched(tmp_path / "one.zarr", one))
    assert one["metrics"] == r["metrics"]
    again = run_video(str(folder), s, plain=True)  # the grown input, unchanged: nothing at all
    assert again["computed"] == []


def test_an_edited_middle_frame_recomputes_from_that_frame_on(full_scene, tmp_path):
    folder, store = tmp_path / "capture", tmp_path / "edit.zarr"
    s = _settings(store, "baseline").to_dict()
    grow_folder(full_scene, folder, STEPS[-1])
    r = run_video(str(folder), s, plain=True)
    before = _writers(store, r["video"])
    frame = folder / "rgb" / sorted(p.name for p in (folder / "rgb").iterdir())[15]
    img = cv2.imread(str(frame))
    img[20:40, 20:40] = 255 - img[20:40, 20:40]
    cv2.imwrite(str(frame), img)
    r = run_video(str(folder), s, plain=True)
    after = _writers(store, r["video"])
    # windows (0,8)(6,14) end before frame 15: kept; (12,20) holds it, (18,26)(24,30) follow it
    assert _written(before, after, layout.WINDOWS) == [2, 3, 4]
    assert _written(before, after, layout.TRACKS) == [2]  # only the window whose frames hold frame 15
    assert r["windows_reused"]["reused"] == 2
    assert r["windows_reused"]["computed"] == {"frames changed": 3}
    v = DepthStore.open(store, mode="r").video(r["video"])
    assert v.read_attrs(r["stitched"])["reused"] == {"from": v.read_attrs(r["stitched"])["reused"]["from"],
                                                     "frames": 8, "first_changed_window": 2}
    edited = tmp_path / "edited"
    shutil.copytree(folder, edited)
    one = run_video(str(edited), _settings(tmp_path / "one.zarr", "baseline").to_dict(), plain=True)
    _equal(_stitched(store, r), _stitched(tmp_path / "one.zarr", one))


def test_prefix_keys_follow_the_frames_up_to_their_end():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (10, 4, 4, 3), dtype=np.uint8)
    a = incremental.FrameKeys(incremental.digests(frames))
    b = incremental.FrameKeys(incremental.digests(frames[:6]))
    assert [a.prefix(t) for t in range(7)] == [b.prefix(t) for t in range(7)]
    edited = frames.copy()
    edited[4, 0, 0, 0] ^= 1
    c = incremental.FrameKeys(incremental.digests(edited))
    assert [a.prefix(t) == c.prefix(t) for t in range(11)] == [True] * 5 + [False] * 6
    assert a.span(5, 10) == c.span(5, 10) != a.span(4, 10)
    assert incremental.first_difference(a.frames, c.frames) == 4
    assert incremental.first_difference(a.frames, b.frames) == 6
    assert json.dumps(a.prefix(10)) and len(a.prefix(10)) == 16


def test_piece_ends_are_those_of_the_streamed_stitch():
    import torch
    from depthsync_tasks.method.stitching import iter_stitched

    class Frames:  # frame-wise identity decode: the pieces iter_stitched cuts
        output_space = "disparity"

        def decode(self, lat):
            return lat[:, 0]

    windows = [(0, 8), (6, 14), (12, 20), (18, 24)]
    read = [torch.full((b - a, 1, 2, 2), float(i)) for i, (a, b) in enumerate(windows)]
    for g in (1, 4):
        ends = [b for _, b, _ in iter_stitched(Frames(), lambda i: read[i], windows, granule=g)]
        assert ends == incremental.piece_ends(windows, g)
        skip = ends[1]
        rest = list(iter_stitched(Frames(), lambda i: read[i], windows, granule=g, skip=skip))
        full = torch.cat([x for _, _, x in iter_stitched(Frames(), lambda i: read[i], windows, granule=g)])
        assert rest[0][0] == skip
        torch.testing.assert_close(torch.cat([x for _, _, x in rest]), full[skip:], rtol=0, atol=0)


def test_normals_of_a_grown_input_copy_whole_batches(tmp_path):
    """The normals of a grown input copy the first NORMALS_BATCH-multiple frames the earlier decode shares
    and estimate the rest, the same values as estimating all."""
    from depthsync_flows import tasks
    from depthsync_tasks.inputs.synthetic import render_scene

    n = tasks.NORMALS_BATCH + 8
    full = render_scene(seed=4, num_frames=n, height=64, width=64).write_folder(tmp_path / "full")
    folder = tmp_path / "capture"

    def normals(store: Path, source: Path):
        s = small_settings(store, normals={"kind": "normals", "name": "depthsync-small-normals", "options": {}})
        vid = DepthStore.open(store).claim_video("capture", str(folder))
        fr = tasks.decode_frames.fn(s.to_dict(), str(source), vid)
        ref = tasks.estimate_normals.fn(s.to_dict(), vid, fr)
        v = DepthStore.open(store, mode="r").video(vid)
        return v.read(ref["path"]), v.read_attrs(ref["path"])

    grow_folder(full, folder, n - 4)
    first, _ = normals(tmp_path / "g.zarr", folder)
    grow_folder(full, folder, n)
    grown, attrs = normals(tmp_path / "g.zarr", folder)
    assert attrs["reused"]["frames"] == tasks.NORMALS_BATCH
    one, attrs_one = normals(tmp_path / "one.zarr", full)
    assert "reused" not in attrs_one
    np.testing.assert_array_equal(grown, one)
    np.testing.assert_array_equal(first[: tasks.NORMALS_BATCH], one[: tasks.NORMALS_BATCH])
