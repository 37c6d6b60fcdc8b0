"""depthsync's computation: pure functions and small classes on tensors and arrays.

This package never imports prefect, zarr or pluggy (a test checks it). Submodules:

* ``protocols``  typed protocols of base models, trackers and normal estimators
* ``config``     method configuration and presets
* ``geometry``   camera geometry: back-projection, warping, normals from depth, PnP
* ``alignment``  least-squares scale/shift, Umeyama similarity, depth <-> disparity
* ``losses``     geometry-guidance losses (reprojection, tracking, normal, smoothness)
* ``windows``    window partition and stitching weights
* ``sampler``    the windowed, guided Euler sampler
* ``guidance``   scale guidance (forward) and geometry guidance (backward)
* ``metrics``    AbsRel, delta1, MFC, ATE, RPE with their alignments
* ``tracking``   OpenCV point trackers (Lucas-Kanade, DIS flow)
* ``inputs``     reading videos, image folders, TUM RGB-D, 7-Scenes and generic folders
* ``synthetic``  procedural indoor scenes with exact depth, normals, poses, intrinsics
"""

__version__ = "0.1.0"
