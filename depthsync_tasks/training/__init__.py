"""Training of the built-in small models: tools that make the shipped weights, never imported by the
pipeline (``depthsync train`` and ``depthsync train-normals`` call them).

* ``data``    RGB-D readers of the training sets, the per-clip target, clip sampling with
              augmentation, the synthetic scene pool
* ``common``  what both trainers share: schedule, seeded generators, EMA, checkpoints, weight export
* ``depth``   the small depth model's loss and :class:`Trainer`
* ``normals`` the small normal estimator's data, loss and :class:`NormalTrainer`

The depth trainer's names are re-exported here (``from depthsync_tasks.training import Trainer``).
"""
from depthsync_tasks.training.common import (
    atomic_torch_save,
    config_from_dict,
    ema_update_,
    export_weights,
    sampling_probabilities,
)
from depthsync_tasks.training.data import (
    AugmentConfig,
    RGBDSequence,
    SyntheticConfig,
    SyntheticPool,
    normalise_disparity,
    prepare_sequence,
    GENERIC_TRAINING_SETS,
    read_frames_folder,
    read_generic_folder,
    read_redwood,
    read_training_sets,
    read_tum,
    render_synthetic,
    resize_rgbd,
    sample_clip_from,
    synthetic_scene_options,
)
from depthsync_tasks.training.depth import (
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

__all__ = [
    "AugmentConfig", "RGBDSequence", "SyntheticConfig", "SyntheticPool", "TrainConfig", "TrainState", "Trainer",
    "aligned_depth_metrics", "atomic_torch_save", "build_state", "config_from_dict", "diffusion_loss", "ema_update_",
    "export_weights", "init_weights", "load_checkpoint", "normalise_disparity", "prepare_sequence",
    "GENERIC_TRAINING_SETS", "read_frames_folder", "read_generic_folder", "read_redwood", "read_training_sets", "read_tum", "render_synthetic", "resize_rgbd",
    "sample_clip_from", "sample_sigmas", "sampling_probabilities", "save_checkpoint", "synthetic_scene_options",
]
