"""What the ``--follow`` tests share (``test_follow``, ``test_follow_pipe``): the window plan, the settings of a
followed run and the stitched arrays it left."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from conftest import small_settings
from depthsync_storage import DepthStore

WINDOW, OVERLAP, FRAMES = 8, 2, 30  # windows (0,8)(6,14)(12,20)(18,26)(24,30)


def follow_settings(store: Path) -> dict:
    """``baseline`` on the small run's settings with :data:`WINDOW` / :data:`OVERLAP`."""
    s = small_settings(store, preset="baseline")
    s.config = s.method().override({"window.size": WINDOW, "window.overlap": OVERLAP}).to_dict()
    return s.to_dict()


def stitched_arrays(store, result) -> dict[str, np.ndarray]:
    """The stitched disparity and depth of a run's ``result``."""
    v = DepthStore.open(store, mode="r").video(result["video"])
    return {n: v.read(f"{result['stitched']}/{n}") for n in ("disparity", "depth")}
