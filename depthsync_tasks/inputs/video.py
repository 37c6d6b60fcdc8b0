"""Video files (``.mp4 .mov .avi .mkv .webm .m4v``): decoded with PyAV, falling back to OpenCV.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from depthsync_tasks.inputs.base import _EXPECTED, InputError, VideoInput


# ----------------------------------------------------------------------------------------------
# readers
# ----------------------------------------------------------------------------------------------
def _read_video(path: Path, stride: int, max_frames: int | None) -> tuple[np.ndarray, float]:
    keep = []
    fps = 30.0
    error = None
    try:
        import av

        with av.open(str(path)) as container:
            streams = container.streams.video
            if not streams:
                raise InputError(f"{path}: the file has no video stream; expected {_EXPECTED}")
            stream = streams[0]
            if stream.average_rate:
                fps = float(stream.average_rate)
            for k, frame in enumerate(container.decode(stream)):
                if k % stride == 0:
                    keep.append(frame.to_ndarray(format="rgb24"))
                    if max_frames is not None and len(keep) >= max_frames:
                        break
    except InputError:
        raise
    except Exception as exc:  # PyAV failed: try OpenCV's decoders
        error, keep = exc, []
    if not keep:
        cap = cv2.VideoCapture(str(path))
        try:
            if cap.isOpened():
                fps = float(cap.get(cv2.CAP_PROP_FPS) or fps) or fps
                k = 0
                while True:
                    ok, frame = cap.read()
                    if not ok:
                        break
                    if k % stride == 0:
                        keep.append(frame[..., ::-1].copy())
                        if max_frames is not None and len(keep) >= max_frames:
                            break
                    k += 1
        finally:
            cap.release()
    if not keep:
        why = f" ({type(error).__name__}: {error})" if error is not None else " (no frames decoded)"
        raise InputError(f"{path}: unreadable, corrupt or empty video{why}; expected a video with at least one frame")
    return np.stack(keep), fps


def _open_video(path: Path, stride, max_frames) -> VideoInput:
    frames, fps = _read_video(path, stride, max_frames)
    return VideoInput(frames=frames, intrinsics=None, gt_depth=None, gt_poses=None, kind="video",
                      source=str(path), fps=fps / stride, files=[path])
