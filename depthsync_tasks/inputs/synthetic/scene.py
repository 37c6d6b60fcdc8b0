"""The rendered scene and its ground truth: :class:`SyntheticScene` (arrays, writers).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch


#: the generator's name written into ``meta.json`` (hashed with the folder's files, so part of
#: every cache key of a rendered input); kept as recorded before the sub-package layout, so a
#: scene rendered now hashes exactly as one rendered before it (``render_scene`` now lives in
#: ``depthsync_tasks.inputs.synthetic``)
GENERATOR_ID = "depthsync_tasks.synthetic.render_scene"

@dataclass
class SyntheticScene:
    """A rendered synthetic sequence with exact ground truth (see the module docstring for units)."""

    rgb: np.ndarray  # uint8 [T,H,W,3]
    depth: np.ndarray  # float32 [T,H,W] metres, z-depth
    normals: np.ndarray  # float32 [T,3,H,W] camera axes, toward the camera
    poses: np.ndarray  # float64 [T,4,4] camera-to-world
    intrinsics: np.ndarray  # float64 [3,3]
    motion_mask: np.ndarray  # bool [T,H,W]
    fps: float = 15.0
    seed: int = 0
    settings: dict = field(default_factory=dict)
    _world: Any = field(default=None, repr=False)

    @property
    def num_frames(self) -> int:
        return int(self.rgb.shape[0])

    def rgb_float(self) -> torch.Tensor:
        """RGB as torch float32 ``[T,3,H,W]`` in ``[0,1]``."""
        return torch.from_numpy(self.rgb).permute(0, 3, 1, 2).float().div_(255.0).contiguous()

    def write_folder(self, path) -> Path:
        """Write the generic folder format read by ``depthsync_tasks.inputs`` (see its docstring):
        ``rgb/000000.png``..., ``depth/000000.png`` (uint16 millimetres), ``poses.txt``,
        ``intrinsics.txt``, ``meta.json``. Returns the folder."""
        import cv2

        path = Path(path)
        (path / "rgb").mkdir(parents=True, exist_ok=True)
        (path / "depth").mkdir(parents=True, exist_ok=True)
        depth_scale = 1000.0
        for t in range(self.num_frames):
            cv2.imwrite(str(path / "rgb" / f"{t:06d}.png"), self.rgb[t][..., ::-1])
            mm = np.clip(np.round(self.depth[t] * depth_scale), 0, 65535).astype(np.uint16)
            cv2.imwrite(str(path / "depth" / f"{t:06d}.png"), mm)
        with open(path / "poses.txt", "w") as f:
            for P in self.poses:
                f.write(" ".join(f"{v:.10g}" for v in P.reshape(-1)) + "\n")
        K = self.intrinsics
        (path / "intrinsics.txt").write_text(f"{K[0, 0]:.10g} {K[1, 1]:.10g} {K[0, 2]:.10g} {K[1, 2]:.10g}\n")
        meta = {
            "depth_scale": depth_scale,
            "fps": self.fps,
            "source": GENERATOR_ID,
            "seed": self.seed,
            "settings": self.settings,
        }
        (path / "meta.json").write_text(json.dumps(meta, indent=2, default=str))
        return path

    def write_video(self, path, fps: float | None = None) -> Path:
        """Write the RGB frames as an mp4 (H.264 via PyAV)."""
        from depthsync_tasks.outputs.visualize import write_video

        return write_video(self.rgb, path, fps=self.fps if fps is None else fps)

    def cast(self, frame: int, pixels: np.ndarray):
        """Cast rays through ``pixels [M,2]`` (x, y) of camera ``frame`` against the analytic scene.

        Returns (z-depth [M] float64, world points [M,3], primitive id [M])."""
        pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
        K, P = self.intrinsics, self.poses[frame]
        dc = np.stack([(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1],
                       np.ones(len(pixels))], -1)
        d = dc @ P[:3, :3].T
        o = tuple(float(v) for v in P[:3, 3])
        t, pid = self._world.trace(o, tuple(np.ascontiguousarray(d[:, a]) for a in range(3)), frame)
        return t, P[:3, 3][None] + t[:, None] * d, pid
