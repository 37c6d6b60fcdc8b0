"""Inputs: reading videos and RGB-D sequences (``readers``; formats described there) and the
procedural synthetic scenes used by tests, the demo and training (``synthetic``).

* ``base``      :class:`VideoInput`, :class:`InputError`, shared reading helpers
* ``video``     video files (PyAV, OpenCV fallback)
* ``folders``   TUM RGB-D, 7-Scenes / SUN3D, the generic folder format, folders of images
* ``readers``   :func:`open_input`, which recognises the format
* ``synthetic`` :func:`~depthsync_tasks.inputs.synthetic.render_scene` and :class:`SyntheticScene`
"""
from depthsync_tasks.inputs.base import IMAGE_SUFFIXES, VIDEO_SUFFIXES, InputError, VideoInput
from depthsync_tasks.inputs.readers import check_input, open_input

__all__ = ["InputError", "VideoInput", "check_input", "open_input", "VIDEO_SUFFIXES", "IMAGE_SUFFIXES"]
