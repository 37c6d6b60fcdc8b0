"""Reading videos and RGB-D sequences into one in-memory form, :class:`VideoInput`.

``open_input(path, resolution=None, stride=1, max_frames=None)`` recognises, in this order:

1. **Video files** ``.mp4 .mov .avi .mkv .webm .m4v``: decoded with PyAV, falling back to OpenCV;
   the frames' presentation times are read from the container (``timestamps``).
2. **TUM RGB-D folders** (also the Bonn RGB-D Dynamic format): ``rgb.txt`` (``timestamp filename``),
   optional ``depth.txt`` and ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, camera-to-world).
   Each colour frame takes the depth frame nearest in time and the pose interpolated between the two
   nearest ground-truth samples (linear in translation, slerp in rotation; nearest sample at the
   ends; no pose when the nearest sample is more than 0.1 s away). Depth is ``value / 5000`` metres.
   Intrinsics: ``intrinsics.txt`` if present, else TUM's calibration picked from the folder name
   (``fr1``/``freiburg1``: 517.3 516.5 318.6 255.3; ``fr2``: 520.9 521.0 325.1 249.7;
   ``fr3``: 535.4 539.2 320.1 247.6), else the ROS default 525 525 319.5 239.5.
3. **7-Scenes folders** (also SUN3D / 3DMatch ``seq-XX`` folders): ``frame-XXXXXX.color.jpg|png``,
   optional ``frame-XXXXXX.depth.png`` (uint16 millimetres, 0 and 65535 invalid) and
   ``frame-XXXXXX.pose.txt`` (4x4 camera-to-world). Intrinsics from ``camera-intrinsics.txt``
   (3x3 matrix or ``fx fy cx cy``), else 585 585 320 240.
4. **The generic folder format** (written by ``synthetic.SyntheticScene.write_folder``)::

       folder/
         rgb/ or color/    colour frames, .png / .jpg / .jpeg, in sorted (natural) name order
         depth/            optional: one 16-bit PNG per colour frame, in the same order;
                           metres = value / depth_scale, 0 = invalid
         meta.json         optional: {"depth_scale": 1000.0, "fps": 30.0}; depth_scale defaults to
                           1000 (millimetres), fps to 30
         poses.txt         optional: one camera-to-world 4x4 matrix per line, row-major, 16 numbers,
                           one line per colour frame
         intrinsics.txt    optional: "fx fy cx cy" (or a 3x3 matrix) at the colour frames' resolution
         timestamps.txt    optional: each colour frame's time in seconds, one per line (increasing),
                           kept in the store and in the exports' time axes

   Camera axes: x right, y down, z forward; pixel centres at integer coordinates (OpenCV).
5. **Folders of images**: ``.png .jpg .jpeg`` at the top level, in natural name order, with an optional
   ``intrinsics.txt``.

``stride`` keeps every ``stride``-th frame and ``max_frames`` caps the count (after the stride);
only the kept frames are read. ``resolution`` is ``(H, W)`` or an int (the target width, aspect kept):
colour is resized with ``INTER_AREA``, depth with nearest neighbour, and the intrinsics are scaled
(``f' = f * s``, ``c' = (c + 0.5) * s - 0.5`` for pixel centres at integers). Invalid ground-truth depth
is 0. Bad input raises :class:`InputError` (a ``ValueError``) naming the path and what was expected.
"""
from __future__ import annotations

from pathlib import Path

from depthsync_tasks.inputs.base import (
    EXPECTED_INPUT,
    IMAGE_SUFFIXES,
    VIDEO_SUFFIXES,
    InputError,
    VideoInput,
    check_args,
    list_images,
    resize_input,
    resize_on_read,
)
from depthsync_tasks.inputs.folders import SEVEN_SCENES_RE, open_7scenes, open_generic, open_images, open_tum
from depthsync_tasks.inputs.video import open_video

__all__ = ["InputError", "VideoInput", "input_kind", "open_input", "VIDEO_SUFFIXES", "IMAGE_SUFFIXES"]


def check_input(path, stride: int = 1, max_frames: int | None = None, strict: bool = False) -> list[str]:
    """The cheap up-front check of an input, before any flow starts: every frame the run would
    read has a readable PNG/JPEG header (PNGs complete to their IEND trailer), colour frames share
    one size, depth frames are 16-bit single-channel PNGs of the colour frames' size, poses and
    intrinsics parse and are finite, and a video's container holds the frames it states (demuxed,
    not decoded). Returns the warnings (a video shorter than it states); :class:`InputError` for
    anything wrong, and for a short video when ``strict``."""
    from depthsync_tasks.inputs.base import headers_only
    from depthsync_tasks.inputs.video import probe_video, truncated

    p = Path(path).expanduser()
    check_args(p, None, stride, max_frames)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder; expected {EXPECTED_INPUT}")
    if p.is_file():
        if p.suffix.lower() not in VIDEO_SUFFIXES:
            raise InputError(f"{p}: not a video file (suffix {p.suffix or 'none'!r}); expected {EXPECTED_INPUT}")
        stated, got = probe_video(p)
        if got == 0:
            raise InputError(f"{p}: unreadable, corrupt or empty video (no frames); "
                             "expected a video with at least one frame")
        if max_frames is not None and (got + stride - 1) // stride >= max_frames:
            return []
        msg = truncated(p, stated, got, strict, log=False)  # the decode that reads it says so, once
        return [msg] if msg else []
    with headers_only() as state:
        open_input(p, stride=stride, max_frames=max_frames)
    colour = next((state["what"][w] for w in ("colour frame", "image") if w in state["what"]), None)
    depth = state["what"].get("depth frame")
    if colour is not None and depth is not None and colour != depth:
        raise InputError(f"{p}: depth frames of size {depth} do not match colour frames of size {colour}; "
                         "expected registered depth at the colour resolution")
    return []


def input_kind(path) -> str:
    """The kind :func:`open_input` reads ``path`` as (the same order of checks), without reading
    frames: ``video``, ``tum``, ``7scenes``, ``generic`` or ``images``; ``""`` when it is none."""
    p = Path(path).expanduser()
    if p.is_file():
        return "video" if p.suffix.lower() in VIDEO_SUFFIXES else ""
    if not p.is_dir():
        return ""
    if (p / "rgb.txt").is_file():
        return "tum"
    if any(SEVEN_SCENES_RE.match(q.name) for q in p.iterdir()):
        return "7scenes"
    if (p / "rgb").is_dir() or (p / "color").is_dir():
        return "generic"
    return "images" if list_images(p) else ""


def open_input(path, resolution=None, stride: int = 1, max_frames: int | None = None, strict: bool = False,
               lazy: bool = False) -> VideoInput:
    """Read a video file or a frame folder (see the module docstring for the formats).

    Args:
        path: video file or folder.
        resolution: None (keep), an int (target width, aspect kept) or ``(H, W)``.
        stride: keep every ``stride``-th frame.
        max_frames: keep at most this many frames (after the stride).
        strict: a video whose decoding ends before the frame count its container states is an
            :class:`InputError` (by default a warning naming both numbers, logged on
            ``depthsync.inputs``).
        lazy: return frames and ground-truth depth as
            :class:`~depthsync_tasks.inputs.lazy.LazyFrames` that read (and resize) only the frames
            asked for, so that no input is held whole in memory (``frames.chunks(n)``); the same
            values as the eager read. A video's frame count is then the container's packet count
            until a full pass has decoded it (``frames.decoded``).

    Returns:
        :class:`VideoInput` with frames ``[T,H,W,3]`` uint8 and what ground truth the format has.

    Raises:
        InputError: missing path, unknown kind of file, corrupt or empty video, folder without
            frames, inconsistent ground truth; the message names the path and what was expected.
    """
    p = Path(path).expanduser()
    check_args(p, resolution, stride, max_frames)
    if lazy:
        from depthsync_tasks.inputs.lazy import lazy_reading

        with lazy_reading():
            return open_input(p, resolution, stride, max_frames, strict)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder; expected {EXPECTED_INPUT}")
    with resize_on_read(resolution) as sized:  # a folder's frames are resized one by one as they are read
        vi = _read(p, stride, max_frames, strict)
    vi.settings = {**vi.settings,  # a reader's own (a video's upright turns)
                   "resolution": list(resolution) if isinstance(resolution, (tuple, list)) else resolution,
                   "stride": int(stride), "max_frames": max_frames}
    native = sized["native"]
    colour = next((native[w] for w in ("colour frame", "image") if w in native), None)
    if vi.gt_depth is not None and (vi.gt_depth.shape != vi.frames.shape[:3]
                                    or native.get("depth frame", colour) != colour):
        raise InputError(f"{p}: depth frames of size {native.get('depth frame') or vi.gt_depth.shape[1:]} do not "
                         f"match colour frames of size {colour or vi.frames.shape[1:3]}; expected registered "
                         "depth at the colour resolution")
    return resize_input(vi, resolution, colour)


def _read(p: Path, stride: int, max_frames: int | None, strict: bool) -> VideoInput:
    """The reader :func:`open_input` picks for ``p``, at the input's own resolution (or, inside
    ``base.resize_on_read``, a folder's frames resized as they are read)."""
    if p.is_file():
        if p.suffix.lower() not in VIDEO_SUFFIXES:
            raise InputError(f"{p}: not a video file (suffix {p.suffix or 'none'!r}); expected {EXPECTED_INPUT}")
        from depthsync_tasks.inputs.lazy import is_lazy
        from depthsync_tasks.inputs.video import open_video_lazy

        vi = (open_video_lazy if is_lazy() else open_video)(p, stride, max_frames, strict)
    elif (p / "rgb.txt").is_file():
        vi = open_tum(p, stride, max_frames)
    elif any(SEVEN_SCENES_RE.match(q.name) for q in p.iterdir()):
        vi = open_7scenes(p, stride, max_frames)
    elif (p / "rgb").is_dir() or (p / "color").is_dir():
        vi = open_generic(p, stride, max_frames)
    else:
        images = list_images(p)
        if not images:
            raise InputError(f"{p}: folder with no frames; expected {EXPECTED_INPUT}")
        vi = open_images(p, images, stride, max_frames)
    return vi
