"""Point trackers on the CPU (``opencv``: pyramidal Lucas-Kanade and DIS optical flow), the
built-in ``PointTracker`` implementations. The trackers are imported (with OpenCV and torch) when first
named; their versions (``versions``) need neither."""
from depthsync_tasks.tracking.versions import DIS_VERSION, LK_VERSION

__all__ = ["DIS_VERSION", "LK_VERSION", "DISFlowTracker", "LucasKanadeTracker", "endpoint_errors", "to_gray_uint8"]

_FROM_OPENCV = ("DISFlowTracker", "LucasKanadeTracker", "endpoint_errors", "to_gray_uint8")


def __getattr__(name: str):
    if name in _FROM_OPENCV:
        from depthsync_tasks.tracking import opencv

        return getattr(opencv, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
