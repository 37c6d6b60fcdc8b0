"""Training of the built-in small models: tools that make the shipped weights, never imported by the
pipeline (``depthsync train`` and ``depthsync train-normals`` call them).

* ``readers`` RGB-D readers of the training sets (Redwood, SUN3D / 7-Scenes layout, TUM, generic)
* ``data``    the per-clip target, clip sampling with augmentation, the synthetic scene pool
* ``common``  what both trainers share: schedule, seeded generators, EMA, checkpoints, weight export
* ``depth``   the small depth model's loss and :class:`Trainer`
* ``normals`` the small normal estimator's data, loss and :class:`NormalTrainer`

The data and depth trainer's names are re-exported here (``from depthsync_tasks.training import Trainer``);
the shared helpers are imported from ``depthsync_tasks.training.common``.
"""
import sys

from depthsync_tasks.training.data import (  # noqa: F401  (re-exported)
    AugmentConfig,
    SyntheticConfig,
    SyntheticPool,
    normalise_disparity,
    prepare_sequence,
    render_synthetic,
    sample_clip_from,
    synthetic_scene_options,
)
from depthsync_tasks.training.depth import (  # noqa: F401  (re-exported)
    TrainConfig,
    Trainer,
    TrainState,
    aligned_depth_metrics,
    build_state,
    diffusion_loss,
    init_weights,
    load_checkpoint,
    sample_sigmas,
    save_checkpoint,
)
from depthsync_tasks.training.readers import (  # noqa: F401  (re-exported)
    GENERIC_TRAINING_SETS,
    RGBDSequence,
    read_frames_folder,
    read_generic_folder,
    read_redwood,
    read_training_sets,
    read_tum,
    resize_rgbd,
)

#: the names of ``readers``, ``data`` and ``depth`` imported above (the shared helpers stay in ``common``)
__all__ = sorted(n for n, v in dict(globals()).items() if not n.startswith("_") and not isinstance(v, type(sys)))
