"""Window partition and blending weights (DepthCrafter's loop)."""
import pytest
import torch

from depthsync_tasks.method.windows import blend_weights, plan_windows, window_overlaps

torch.set_num_threads(1)


def depthcrafter_loop(T, size, overlap):
    """Direct transcription of DepthCrafter's ``while idx_start < num_frames - overlap`` loop."""
    if T <= size:
        size, overlap = T, 0
    stride, start, out = size - overlap, 0, []
    while start < T - overlap:
        out.append((start, min(start + size, T)))
        start += stride
    return out


@pytest.mark.parametrize(
    "T,size,overlap",
    [(200, 110, 25), (110, 110, 25), (50, 110, 25), (90, 30, 10), (91, 30, 10), (12, 8, 4), (7, 3, 0), (1, 5, 2)],
)
def test_plan_windows_matches_depthcrafter_loop(T, size, overlap):
    assert plan_windows(T, size, overlap) == depthcrafter_loop(T, size, overlap)


def test_plan_windows_hand_computed():
    assert plan_windows(200, 110, 25) == [(0, 110), (85, 195), (170, 200)]
    assert plan_windows(12, 8, 4) == [(0, 8), (4, 12)]


@pytest.mark.parametrize("T,size,overlap", [(300, 90, 25), (1000, 110, 25), (95, 90, 30), (17, 5, 4)])
def test_plan_windows_cover_video_and_share_overlap(T, size, overlap):
    wins = plan_windows(T, size, overlap)
    assert wins[0][0] == 0 and wins[-1][1] == T
    assert all(e - s <= size for s, e in wins)
    assert window_overlaps(wins)[1:] == [overlap] * (len(wins) - 1)


@pytest.mark.parametrize(
    "args,msg",
    [((10, 5, 5), "overlap must be smaller"), ((10, 5, 7), "overlap must be smaller"),
     ((10, 5, -1), "overlap must be >= 0"), ((0, 5, 1), "num_frames"), ((10, 0, 0), "size"),
     ((10.0, 5, 1), "num_frames must be an int")],
)
def test_plan_windows_errors(args, msg):
    with pytest.raises(ValueError, match=msg):
        plan_windows(*args)


def test_window_overlaps_rejects_gaps():
    with pytest.raises(ValueError, match="overlap or touch"):
        window_overlaps([(0, 5), (6, 10)])
    with pytest.raises(ValueError, match="start at frame 0"):
        window_overlaps([(1, 5)])


def test_blend_weights():
    assert torch.equal(blend_weights(5), torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0]))
    assert blend_weights(0).numel() == 0
    assert torch.equal(blend_weights(1), torch.tensor([0.0]))
    with pytest.raises(ValueError, match="overlap"):
        blend_weights(-1)
