"""Point trackers on the CPU (``opencv``: pyramidal Lucas-Kanade and DIS optical flow), the
built-in ``PointTracker`` implementations."""
from depthsync_tasks.tracking.opencv import (
    DIS_VERSION,
    LK_VERSION,
    DISFlowTracker,
    LucasKanadeTracker,
    endpoint_errors,
    to_gray_uint8,
)

__all__ = ["DIS_VERSION", "LK_VERSION", "DISFlowTracker", "LucasKanadeTracker", "endpoint_errors", "to_gray_uint8"]
