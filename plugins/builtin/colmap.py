"""The ``colmap`` camera estimator: structure from motion with pycolmap (COLMAP's Python bindings, the
optional extra ``depthsync[colmap]``).

SIFT features (``features=`` per frame), sequential matching (``overlap=`` neighbours; ``loop=true`` with a
``vocab_tree=PATH`` adds loop closure), then the global mapper (``mapper=global``, GLOMAP) or COLMAP's
incremental one (``mapper=incremental``). One camera for the video: SIMPLE_RADIAL, self-calibrated, when
the input has no intrinsics; else PINHOLE at the input's, held fixed. Frames the mapper cannot register
are ``registered = False`` (left as predicted by the anchoring), never interpolated.

Everything it writes lives in ``workdir`` (the flow gives a folder beside the store, named by the camera
task's key): the frames as PNG, ``database.db``, the model in ``sparse/``. Each stage leaves a marker when
it is complete, so a run killed after the extraction or the matching goes on from there, and one killed
after the mapping reads the model back.
"""
from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from depthsync_tasks.protocols import Cameras

COLMAP_VERSION = "1"

MISSING = "camera estimator 'colmap' needs pycolmap: pip install 'depthsync[colmap]' (or pip install pycolmap)"


def _pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise ImportError(MISSING) from None
    return pycolmap


def pycolmap_version() -> str:
    try:
        from importlib.metadata import version

        return version("pycolmap")
    except Exception:
        return "not installed"


class ColmapCameras:
    """Options: ``mapper`` (``global``, default, or ``incremental``), ``features`` (SIFT features per
    frame, 2048), ``overlap`` (sequential matching's neighbours, 10), ``loop`` (loop closure, needs
    ``vocab_tree``, a COLMAP vocabulary tree file), ``threads`` (default: every core), ``seed`` (0),
    ``min_registered`` (fewer registered frames than this, 3 by default, is a failure: none are used),
    ``verbose`` (COLMAP's own log lines on stderr; by default they are silenced and the run says the outcome)."""

    name = "colmap"
    version = COLMAP_VERSION

    def __init__(self, mapper: str = "global", features: int = 2048, overlap: int = 10, loop: bool = False,
                 vocab_tree: str | None = None, threads: int = -1, seed: int = 0, min_registered: int = 3,
                 verbose: bool = False):
        _pycolmap()
        if mapper not in ("global", "incremental"):
            raise ValueError(f"colmap: mapper must be 'global' or 'incremental', got {mapper!r}")
        for opt, v, least in (("features", features, 64), ("overlap", overlap, 1), ("min_registered",
                                                                                   min_registered, 2)):
            if not isinstance(v, int) or isinstance(v, bool) or v < least:
                raise ValueError(f"colmap: {opt} must be an integer >= {least}, got {v!r}")
        if loop and not vocab_tree:
            raise ValueError("colmap: loop=true needs vocab_tree=PATH (a COLMAP vocabulary tree file)")
        if vocab_tree and not os.path.isfile(str(vocab_tree)):
            raise FileNotFoundError(f"colmap: vocab_tree {vocab_tree!r} does not exist")
        self.mapper, self.features, self.overlap, self.loop = mapper, features, overlap, bool(loop)
        self.vocab_tree, self.threads, self.seed, self.min_registered = vocab_tree, int(threads), int(seed), \
            min_registered
        self.verbose = bool(verbose)

    # ------------------------------------------------------------------ stages
    def _images(self, frames: np.ndarray, folder: Path) -> list[str]:
        import cv2

        folder.mkdir(parents=True, exist_ok=True)
        names = [f"{t:06d}.png" for t in range(len(frames))]
        for name, img in zip(names, frames):
            p = folder / name
            if not p.is_file():
                tmp = folder / f".{name}"
                cv2.imwrite(str(tmp), np.ascontiguousarray(img[..., ::-1]))  # RGB -> BGR
                os.replace(tmp, p)
        return names

    def _extract(self, pc, db: Path, images: Path, names: list[str], K: np.ndarray | None) -> None:
        reader = pc.ImageReaderOptions()
        if K is None:
            reader.camera_model = "SIMPLE_RADIAL"
        else:  # COLMAP's principal point: the top-left pixel's centre at (0.5, 0.5)
            reader.camera_model = "PINHOLE"
            reader.camera_params = f"{K[0, 0]},{K[1, 1]},{K[0, 2] + 0.5},{K[1, 2] + 0.5}"
        opts = pc.FeatureExtractionOptions()
        opts.sift.max_num_features = self.features
        opts.num_threads = self.threads
        opts.use_gpu = False
        pc.extract_features(db, images, image_names=names, camera_mode=pc.CameraMode.SINGLE, reader_options=reader,
                            extraction_options=opts, device=pc.Device.cpu)

    def _match(self, pc, db: Path) -> None:
        pairing = pc.SequentialPairingOptions()
        pairing.overlap = self.overlap
        pairing.num_threads = self.threads
        if self.loop:
            pairing.loop_detection = True
            pairing.vocab_tree_path = str(self.vocab_tree)
        matching = pc.FeatureMatchingOptions()
        matching.num_threads = self.threads
        matching.use_gpu = False
        pc.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pc.Device.cpu)

    def _map(self, pc, db: Path, images: Path, out: Path, fixed_k: bool) -> dict[int, Any]:
        out.mkdir(parents=True, exist_ok=True)
        if self.mapper == "global":
            opts = pc.GlobalPipelineOptions()
            opts.num_threads = self.threads
            opts.random_seed = self.seed
            if fixed_k:
                ba = opts.mapper.bundle_adjustment
                ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
            return pc.global_mapping(db, images, out, options=opts)
        opts = pc.IncrementalPipelineOptions()
        opts.num_threads = self.threads
        opts.random_seed = self.seed
        if fixed_k:
            opts.ba_refine_focal_length = opts.ba_refine_principal_point = opts.ba_refine_extra_params = False
        return pc.incremental_mapping(db, images, out, options=opts)

    # ------------------------------------------------------------------ the estimate
    def estimate(self, frames: np.ndarray, intrinsics: np.ndarray | None = None,
                 workdir: str | None = None) -> Cameras:
        pc = _pycolmap()
        pc.logging.minloglevel = 0 if self.verbose else 3  # glog: INFO, or FATAL only
        T, H, W = (int(v) for v in frames.shape[:3])
        if workdir is None:  # outside the flow: a folder of its own that the caller does not keep
            workdir = tempfile.mkdtemp(prefix="depthsync-colmap-")
        work = Path(workdir)
        work.mkdir(parents=True, exist_ok=True)
        images, db, sparse = work / "images", work / "database.db", work / "sparse"
        K_in = None if intrinsics is None else np.asarray(intrinsics, np.float64)
        seconds: dict[str, float] = {}

        def stage(name: str, fn) -> None:
            marker = work / f"{name}.done"
            if marker.is_file():
                seconds[name] = float(json.loads(marker.read_text()).get("seconds", 0.0))
                return
            t0 = time.perf_counter()
            fn()
            seconds[name] = time.perf_counter() - t0
            marker.write_text(json.dumps({"seconds": seconds[name]}))

        names = self._images(frames, images)
        if not (work / "extract.done").is_file() and db.exists():
            db.unlink()  # a database an extraction was killed in: start it again
        stage("extract", lambda: self._extract(pc, db, images, names, K_in))
        stage("match", lambda: self._match(pc, db))
        failure = None
        if not (work / "map.done").is_file():
            t0 = time.perf_counter()
            try:
                self._map(pc, db, images, sparse, K_in is not None)
            except Exception as exc:  # the mappers raise when they find no initial pair: a result, not a crash
                failure = f"the {self.mapper} mapper failed ({' '.join(str(exc).split())})"
            seconds["map"] = time.perf_counter() - t0
            (work / "map.done").write_text(json.dumps({"seconds": seconds["map"], "failure": failure}))
        else:
            done = json.loads((work / "map.done").read_text())
            seconds["map"], failure = float(done.get("seconds", 0.0)), done.get("failure")
        return self._read(pc, sparse, T, H, W, K_in, seconds, failure, str(work))

    def _read(self, pc, sparse: Path, T: int, H: int, W: int, K_in, seconds, failure, work: str) -> Cameras:
        from depthsync_tasks.geometry.cameras_io import c2w_from_w2c

        best, best_n = None, 0
        for sub in sorted(p for p in sparse.glob("*") if p.is_dir()) if sparse.is_dir() else []:
            if not ((sub / "images.bin").is_file() or (sub / "images.txt").is_file()):
                continue
            rec = pc.Reconstruction(str(sub))
            if rec.num_reg_images() > best_n:
                best, best_n = (sub, rec), rec.num_reg_images()
        poses = np.tile(np.full((4, 4), np.nan), (T, 1, 1))
        registered = np.zeros(T, dtype=bool)
        info: dict[str, Any] = {"mapper": self.mapper, "seconds": {k: round(v, 3) for k, v in seconds.items()},
                                "workdir": work, "pycolmap": pycolmap_version(), "frames": T}
        K = K_in
        if best is not None:
            sub, rec = best
            cam = None
            for img in rec.images.values():
                if not img.has_pose:
                    continue
                t = int(Path(img.name).stem)
                M = np.asarray(img.cam_from_world().matrix(), np.float64)  # [3,4] world -> camera
                poses[t], registered[t] = c2w_from_w2c(M[:, :3], M[:, 3]), True
                cam = img.camera
            if cam is not None:
                Kc = np.asarray(cam.calibration_matrix(), np.float64)
                Kc[0, 2] -= 0.5
                Kc[1, 2] -= 0.5
                K = Kc
                info.update({"camera_model": cam.model_name, "camera_params": [float(v) for v in cam.params]})
            info.update({"model": str(sub), "points": int(rec.num_points3D()),
                         "reprojection_error_px": float(rec.compute_mean_reprojection_error()),
                         "models": len([p for p in sparse.glob("*") if p.is_dir()])})
        n = int(registered.sum())
        info["registered"] = n
        if n < self.min_registered:
            why = failure or (f"fewer than min_registered {self.min_registered}: too little texture, or a camera "
                              "that only turns?")
            info["why"] = why
            registered[:] = False
            poses[:] = np.nan
        if K is None:  # nothing calibrated and no input camera: the decode's default, said so by the flow
            from depthsync_tasks.geometry import default_intrinsics

            K = default_intrinsics(H, W)
            info["intrinsics"] = "default (nothing registered)"
        return Cameras(poses, np.asarray(K, np.float64), registered, info)
