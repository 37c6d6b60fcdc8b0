"""Writers of a video's nodes outside a run (issue 40): an export and the upsample after a run hold the
video's lock as a run does, so a run or prune of the video and they never overlap; the tracks task
reads a video file's window once (seeking), not from frame 0 for every window; a SIGKILL's leftovers
(zarr's ``*.partial`` temporaries, bare folders) are removed by prune and by the next writer."""
from __future__ import annotations

import shutil
import threading
import time

import numpy as np
import pytest
from conftest import SMALL, small_settings
from depthsync_flows import export as E
from depthsync_flows import tasks
from depthsync_storage import DepthStore, VideoInUse, layout


@pytest.fixture(scope="module")
def stitched(decoded_store, tmp_path_factory):
    """A copy of the decoded store with a finished baseline run (3 windows, stitched)."""
    dst = tmp_path_factory.mktemp("writers") / "store.zarr"
    shutil.copytree(decoded_store["store"], dst)
    s = small_settings(dst, preset="baseline")
    d = decoded_store
    wset = tasks.windows_key(s, d["frames"], d["windows"], d["tracks_set"], d["normals"])
    prev = None
    for i, w in enumerate(d["windows"]):
        o = SMALL["overlap"] if i else 0
        prev = tasks.denoise.fn(s.to_dict(), d["video_id"], wset, i, w, o, prev and prev["key"], d["tracks"][i],
                                d["normals"], d["frames"])
    st = tasks.stitch.fn(s.to_dict(), d["video_id"], wset, [list(w) for w in d["windows"]], prev["key"], d["frames"])
    return {"store": str(dst), "video": d["video_id"], "path": st["path"]}


def _upsampled(d) -> list[str]:
    return DepthStore.open(d["store"]).video(d["video"]).children(layout.UPSAMPLED)


@pytest.mark.parametrize("how", ["export", "upsample"])
def test_export_and_upsample_stop_at_once_on_a_held_lock(stitched, tmp_path, monkeypatch, how):
    """With DEPTHSYNC_LOCK_TIMEOUT=0 and the video's lock held elsewhere (a run or prune), an export or
    the run's upsample stops with the one-line "in use" error and writes nothing."""
    monkeypatch.setenv("DEPTHSYNC_LOCK_TIMEOUT", "0")
    before = _upsampled(stitched)
    out = tmp_path / "out"
    with DepthStore.open(stitched["store"]).lock_video(stitched["video"]):
        with pytest.raises(VideoInUse, match=r"is in use by process \d+") as exc:
            if how == "export":
                E.export(stitched["store"], ["npz"], str(out), output_resolution=(96, 96))
            else:
                E.upsample_to(stitched["store"], stitched["video"], stitched["path"], (96, 96))
    assert "\n" not in str(exc.value)
    assert _upsampled(stitched) == before and not (out.exists() and any(out.iterdir()))


def test_export_waits_for_the_lock_then_writes(stitched, tmp_path, monkeypatch):
    """Without a timeout the export waits while another holder has the video and writes after it lets go."""
    monkeypatch.delenv("DEPTHSYNC_LOCK_TIMEOUT", raising=False)
    out, result, released = tmp_path / "out", {}, {}

    def export():
        result["rec"] = E.export(stitched["store"], ["npz"], str(out), output_resolution=(80, 80))
        result["at"] = time.monotonic()

    with DepthStore.open(stitched["store"]).lock_video(stitched["video"]):
        t = threading.Thread(target=export)
        t.start()
        time.sleep(2.0)
        assert t.is_alive() and not (out.exists() and any(out.iterdir()))  # waiting, nothing written
        released["at"] = time.monotonic()
    t.join(120)
    assert result["at"] >= released["at"] and np.load(result["rec"][0]["files"]["npz"])["depth"].shape[1:] == (80, 80)
