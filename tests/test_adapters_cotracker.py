"""CoTracker3 through torch.hub from a local repository made here: a ``hubconf.py`` whose
``cotracker3_offline`` returns a model with CoTracker3's call signature and output layout
(``model(video [B,T,3,H,W] float 0-255, grid_size=G, grid_query_frame=0) -> (tracks [B,T,N,2],
visibility [B,T,N])``) whose motion comes from the checkpoint, so loading, grid queries,
chunking, visibility and the conversion to Tracks are exercised."""
import textwrap

import numpy as np
import pytest
import torch

from depthsync_plugins import get_registry
from depthsync_plugins.builtin import cotracker as ct
from depthsync_plugins.builtin.locate import WeightsNotFoundError

from depthsync_tasks.protocols import PointTracker

torch.set_num_threads(1)

HUBCONF = textwrap.dedent('''
    import torch

    dependencies = ["torch"]


    class _Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.velocity = torch.nn.Parameter(torch.zeros(2))  # pixels per frame, from the checkpoint


    class Predictor(torch.nn.Module):
        """CoTracker3's predictor layout: .model holds the weights; forward as CoTrackerPredictor."""

        calls = []

        def __init__(self):
            super().__init__()
            self.model = _Net()

        def forward(self, video, queries=None, grid_size=0, grid_query_frame=0, backward_tracking=False):
            B, T, C, H, W = video.shape
            assert C == 3 and video.dtype == torch.float32 and video.max() > 1.5 and video.max() <= 255
            Predictor.calls.append(T)
            ys, xs = torch.meshgrid(torch.linspace(0, H - 1, grid_size), torch.linspace(0, W - 1, grid_size),
                                    indexing="ij")
            q = torch.stack([xs.flatten(), ys.flatten()], -1)  # [N,2] (x, y)
            t = torch.arange(T, dtype=torch.float32).view(T, 1, 1)
            tracks = (q[None] + t * self.model.velocity.view(1, 1, 2))[None].expand(B, -1, -1, -1)
            vis = torch.ones(B, T, q.shape[0], dtype=torch.bool)
            vis[:, -1, 0] = False  # the tracker's own occlusion flag
            return tracks, vis


    def cotracker3_offline(pretrained=True, **kwargs):
        assert not pretrained, "the adapter must never ask the hub for pretrained weights"
        return Predictor()
''')


@pytest.fixture(scope="module")
def hub(tmp_path_factory):
    root = tmp_path_factory.mktemp("cotracker")
    repo = root / "co-tracker"
    repo.mkdir()
    (repo / "hubconf.py").write_text(HUBCONF)
    ckpt = root / "scaled_offline.pth"
    torch.save({"model": {"velocity": torch.tensor([3.0, 1.0])}}, ckpt)
    return repo, ckpt


def test_tracks_through_the_local_hub_with_chunks(hub):
    repo, ckpt = hub
    tr = get_registry().create("tracker", "cotracker3", repo=str(repo), checkpoint=str(ckpt), grid_size=4, chunk=4,
                               device="cpu")
    assert isinstance(tr, PointTracker) and tr.version == ct.version_for(str(repo), str(ckpt))
    rgb = torch.rand(7, 3, 24, 32, generator=torch.Generator().manual_seed(0))
    out = tr.track(rgb)
    # chunks of 4 frames sharing one: [0,4), [3,7); 16 grid points each
    assert out.points.shape == (32, 7, 2) and out.visible.shape == (32, 7)
    assert type(tr.model).calls[-2:] == [4, 4]
    first, second = out.points[:16], out.points[16:]
    np.testing.assert_allclose(first[:, 1] - first[:, 0], np.tile([3.0, 1.0], (16, 1)), atol=1e-5)  # checkpoint loaded
    np.testing.assert_allclose(second[:, 3], first[:, 0], atol=1e-5)  # chunk 2's grid at its first frame (3)
    assert not out.visible[:16, 4:].any() and not out.visible[16:, :3].any()  # invisible outside their chunk
    assert not out.visible[0, 3] and not out.visible[16, 6]  # the tracker's occlusion flag kept
    x, y = out.points[..., 0], out.points[..., 1]
    outside = (x > 31) | (y > 23)
    assert outside.any() and not (out.visible & outside).any()  # points leaving the image are invisible


def test_missing_code_or_checkpoint_one_line(tmp_path, hub):
    repo, ckpt = hub
    for kwargs, what in (({}, "repo not given"), ({"repo": str(tmp_path)}, "no hubconf.py"),
                         ({"repo": str(repo), "checkpoint": str(tmp_path / "x.pth")},
                          "x.pth (checkpoint; no such file)")):
        with pytest.raises(WeightsNotFoundError) as err:
            ct.CoTracker3(**kwargs)
        msg = str(err.value)
        assert "\n" not in msg and what in msg and "git" not in msg.split("tried")[0]
        assert "facebookresearch/co-tracker" in msg and "checkpoint=FILE" in msg
