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

Speed: ``speed=fast`` (:data:`SPEEDS`) extracts at a longest side of 320 pixels, 1024 features, and matches
5 neighbours without the quadratic overlap, with one round of the global mapper's bundle adjustment; each of
these is an option of its own too. The options a user gives are the camera task's key (the flow keys the
options as given), so ``speed`` left out keeps the keys and the cameras of before.

A video that grows: the flow's folders of one video sit side by side (one per camera key), and each holds a
:data:`MANIFEST` of its frames' digests and settings. A new folder whose frames extend those of a finished
one with the same settings starts from a copy of its database: only the new frames are extracted, the
sequential matching skips the pairs it already has, and the mapper maps the grown database again
(``grow_map=remap``) or, with ``grow_map=continue``, COLMAP's incremental mapper registers the new frames
into the earlier model. ``info["reused"]`` says what was reused; ``grow=false`` starts from nothing.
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


#: the named settings of ``speed=``: the values of the options it governs that the user leaves unset.
#: ``default`` is COLMAP's own defaults (the estimator as it was before ``speed``); ``fast`` was chosen on TUM
#: fr1_rpy and the synthetic walks at 640x480 (docs/measurements.md, "Estimated cameras", never on 7-Scenes)
SPEEDS: dict[str, dict[str, Any]] = {
    "default": {"features": 2048, "overlap": 10, "max_image_size": 0, "quadratic_overlap": True,
                "ba_iterations": 0},
    "fast": {"features": 1024, "overlap": 5, "max_image_size": 320, "quadratic_overlap": False,
             "ba_iterations": 1},
}

#: the file of a workdir that says which frames and settings its database holds (for a grown video)
MANIFEST = "frames.json"


def frame_digests(frames: np.ndarray) -> list[str]:
    """One hex digest per frame (sha256 of its uint8 pixels, shape and dtype; 16 bytes)."""
    import hashlib

    a = np.ascontiguousarray(frames)
    head = f"{a.dtype.str}{a.shape[1:]}".encode()
    return [hashlib.sha256(head + a[i].tobytes()).hexdigest()[:32] for i in range(a.shape[0])]


class ColmapCameras:
    """Options: ``mapper`` (``global``, default, or ``incremental``), ``speed`` (a named setting of the
    options below that are left unset: ``default``, COLMAP's own values, or ``fast``; :data:`SPEEDS`),
    ``features`` (SIFT features per frame, 2048), ``max_image_size`` (the extraction's longest side in pixels,
    0: the frames' own), ``overlap`` (sequential matching's neighbours, 10), ``quadratic_overlap`` (also match
    the neighbours 2, 4, 8, ... frames on, COLMAP's default true), ``ba_iterations`` (the global mapper's
    rounds of bundle adjustment and the incremental one's global bundle adjustments' refinements, 0:
    COLMAP's), ``loop`` (loop closure, needs ``vocab_tree``, a COLMAP vocabulary tree file), ``threads``
    (default: every core), ``seed`` (0), ``min_registered`` (fewer registered frames than this, 3 by default,
    is a failure: none are used), ``grow`` (true: reuse the features and matches of an earlier estimate of a
    prefix of the same frames, a sibling of ``workdir``), ``verbose`` (COLMAP's own log lines on stderr; by
    default they are silenced and the run says the outcome)."""

    name = "colmap"
    version = COLMAP_VERSION

    def __init__(self, mapper: str = "global", features: int | None = None, overlap: int | None = None,
                 loop: bool = False, vocab_tree: str | None = None, threads: int = -1, seed: int = 0,
                 min_registered: int = 3, verbose: bool = False, speed: str = "default",
                 max_image_size: int | None = None, quadratic_overlap: bool | None = None,
                 ba_iterations: int | None = None, grow: bool = True, grow_map: str = "remap"):
        _pycolmap()
        if mapper not in ("global", "incremental"):
            raise ValueError(f"colmap: mapper must be 'global' or 'incremental', got {mapper!r}")
        if speed not in SPEEDS:
            raise ValueError(f"colmap: speed must be one of {', '.join(SPEEDS)}, got {speed!r}")
        given = {"features": features, "overlap": overlap, "max_image_size": max_image_size,
                 "quadratic_overlap": quadratic_overlap, "ba_iterations": ba_iterations}
        chosen = {k: (SPEEDS[speed][k] if v is None else v) for k, v in given.items()}
        features, overlap, max_image_size = chosen["features"], chosen["overlap"], chosen["max_image_size"]
        ba_iterations = chosen["ba_iterations"]
        for opt, v, least in (("features", features, 64), ("overlap", overlap, 1), ("min_registered",
                                                                                   min_registered, 2),
                              ("max_image_size", max_image_size, 0), ("ba_iterations", ba_iterations, 0)):
            if not isinstance(v, int) or isinstance(v, bool) or v < least:
                raise ValueError(f"colmap: {opt} must be an integer >= {least}, got {v!r}")
        if 0 < max_image_size < 64:
            raise ValueError(f"colmap: max_image_size must be 0 (the frames' size) or >= 64, got {max_image_size}")
        if not isinstance(chosen["quadratic_overlap"], bool):
            raise ValueError(f"colmap: quadratic_overlap must be true or false, got {chosen['quadratic_overlap']!r}")
        self.speed, self.max_image_size, self.ba_iterations = speed, max_image_size, ba_iterations
        self.quadratic_overlap, self.grow = chosen["quadratic_overlap"], bool(grow)
        if grow_map not in ("remap", "continue"):
            raise ValueError(f"colmap: grow_map must be 'remap' or 'continue', got {grow_map!r}")
        self.grow_map = grow_map
        if loop and not vocab_tree:
            raise ValueError("colmap: loop=true needs vocab_tree=PATH (a COLMAP vocabulary tree file)")
        if vocab_tree and not os.path.isfile(str(vocab_tree)):
            raise FileNotFoundError(f"colmap: vocab_tree {vocab_tree!r} does not exist")
        self.mapper, self.features, self.overlap, self.loop = mapper, features, overlap, bool(loop)
        self.vocab_tree, self.threads, self.seed, self.min_registered = vocab_tree, int(threads), int(seed), \
            min_registered
        self.verbose = bool(verbose)

    # ------------------------------------------------------------------ stages
    def settings(self) -> dict[str, Any]:
        """The options that decide the database and the model (not ``threads`` or ``verbose``)."""
        return {"mapper": self.mapper, "features": self.features, "overlap": self.overlap, "loop": self.loop,
                "vocab_tree": self.vocab_tree, "seed": self.seed, "max_image_size": self.max_image_size,
                "quadratic_overlap": self.quadratic_overlap, "ba_iterations": self.ba_iterations}

    def _images(self, frames: np.ndarray, folder: Path, reuse: Path | None = None, n_reuse: int = 0) -> list[str]:
        import cv2

        folder.mkdir(parents=True, exist_ok=True)
        names = [f"{t:06d}.png" for t in range(len(frames))]
        for t, (name, img) in enumerate(zip(names, frames)):
            p = folder / name
            if p.is_file():
                continue
            tmp = folder / f".{name}"
            if reuse is not None and t < n_reuse and (reuse / name).is_file():
                try:  # the earlier estimate's file of the same frame
                    os.link(reuse / name, tmp)
                except OSError:
                    import shutil

                    shutil.copyfile(reuse / name, tmp)
            else:  # OpenCV's default PNG setting: an explicit level 1 measured 2x slower (0.046 s against 0.021)
                cv2.imwrite(str(tmp), np.ascontiguousarray(img[..., ::-1]))  # RGB -> BGR
            os.replace(tmp, p)
        return names

    def _extract(self, pc, db: Path, images: Path, names: list[str], K: np.ndarray | None,
                 camera_id: int = -1) -> None:
        reader = pc.ImageReaderOptions()
        if camera_id > 0:  # a grown video: the new frames share the earlier estimate's camera
            reader.existing_camera_id = camera_id
        if K is None:
            reader.camera_model = "SIMPLE_RADIAL"
        else:  # COLMAP's principal point: the top-left pixel's centre at (0.5, 0.5)
            reader.camera_model = "PINHOLE"
            reader.camera_params = f"{K[0, 0]},{K[1, 1]},{K[0, 2] + 0.5},{K[1, 2] + 0.5}"
        opts = pc.FeatureExtractionOptions()
        opts.sift.max_num_features = self.features
        if self.max_image_size:
            opts.max_image_size = self.max_image_size
        opts.num_threads = self.threads
        opts.use_gpu = False
        pc.extract_features(db, images, image_names=names, camera_mode=pc.CameraMode.SINGLE, reader_options=reader,
                            extraction_options=opts, device=pc.Device.cpu)

    def _match(self, pc, db: Path) -> None:
        pairing = pc.SequentialPairingOptions()
        pairing.overlap = self.overlap
        pairing.quadratic_overlap = self.quadratic_overlap
        pairing.num_threads = self.threads
        if self.loop:
            pairing.loop_detection = True
            pairing.vocab_tree_path = str(self.vocab_tree)
        matching = pc.FeatureMatchingOptions()
        matching.num_threads = self.threads
        matching.use_gpu = False
        pc.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pc.Device.cpu)

    def _map(self, pc, db: Path, images: Path, out: Path, fixed_k: bool,
             start: Path | None = None) -> dict[int, Any]:
        out.mkdir(parents=True, exist_ok=True)
        if start is not None:  # a grown video, grow_map=continue: the incremental mapper from the earlier model
            opts = self._incremental_options(pc, fixed_k)
            opts.multiple_models = False
            return pc.incremental_mapping(db, images, out / "0", options=opts, input_path=start)
        if self.mapper == "global":
            opts = pc.GlobalPipelineOptions()
            opts.num_threads = self.threads
            opts.random_seed = self.seed
            if self.ba_iterations:
                opts.mapper.ba_num_iterations = self.ba_iterations
            if fixed_k:
                ba = opts.mapper.bundle_adjustment
                ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
            return pc.global_mapping(db, images, out, options=opts)
        opts = self._incremental_options(pc, fixed_k)
        return pc.incremental_mapping(db, images, out, options=opts)

    def _incremental_options(self, pc, fixed_k: bool):
        opts = pc.IncrementalPipelineOptions()
        opts.num_threads = self.threads
        opts.random_seed = self.seed
        if self.ba_iterations:
            opts.ba_global_max_refinements = self.ba_iterations
        if fixed_k:
            opts.ba_refine_focal_length = opts.ba_refine_principal_point = opts.ba_refine_extra_params = False
        return opts

    # ------------------------------------------------------------------ a grown video
    def _signature(self, H: int, W: int, K: np.ndarray | None) -> dict[str, Any]:
        return {"version": COLMAP_VERSION, "settings": self.settings(), "size": [H, W],
                "intrinsics": None if K is None else [float(v) for v in np.asarray(K, np.float64).ravel()]}

    def _prefix(self, work: Path, digests: list[str], sig: dict[str, Any]) -> tuple[Path, int] | None:
        """The sibling workdir (same parent) of the longest earlier estimate, with the same settings, size
        and camera, whose frames are a proper prefix of ``digests`` and whose matching is complete."""
        best: tuple[Path, int] | None = None
        for other in sorted(work.parent.iterdir()) if work.parent.is_dir() else []:
            if other == work or not (other / "match.done").is_file() or not (other / MANIFEST).is_file():
                continue
            try:
                m = json.loads((other / MANIFEST).read_text())
            except (OSError, ValueError):
                continue
            d = m.get("digests") or []
            if m.get("signature") == sig and 0 < len(d) < len(digests) and d == digests[:len(d)] and \
                    (best is None or len(d) > best[1]):
                best = (other, len(d))
        return best

    @staticmethod
    def _counts(db: Path) -> dict[str, int]:
        """Images with features and image pairs verified in a COLMAP database (sqlite)."""
        import sqlite3

        if not db.is_file():
            return {"images_with_features": 0, "pairs": 0}
        con = sqlite3.connect(str(db))
        try:
            kp = con.execute("SELECT COUNT(*) FROM keypoints WHERE rows > 0").fetchone()[0]
            pairs = con.execute("SELECT COUNT(*) FROM two_view_geometries").fetchone()[0]
        finally:
            con.close()
        return {"images_with_features": int(kp), "pairs": int(pairs)}

    @staticmethod
    def _camera_id(db: Path) -> int:
        import sqlite3

        con = sqlite3.connect(str(db))
        try:
            row = con.execute("SELECT camera_id FROM images ORDER BY image_id LIMIT 1").fetchone()
        finally:
            con.close()
        return int(row[0]) if row else -1

    # ------------------------------------------------------------------ the estimate
    def estimate(self, frames: np.ndarray, intrinsics: np.ndarray | None = None,
                 workdir: str | None = None) -> Cameras:
        """Grown video: when ``workdir`` is new and a sibling folder holds an estimate (same settings, size
        and camera) of a prefix of ``frames`` (``grow``, by each frame's digest in its :data:`MANIFEST`),
        its database is copied and only the new frames are extracted; the sequential matching skips the
        pairs the database already has; the mapper maps the grown database from scratch (``grow_map=remap``)
        or registers the new frames into the earlier model (``continue``). ``info["reused"]`` says what was
        reused; ``info["features"]`` counts the database's images with features and its verified pairs."""
        pc = _pycolmap()
        pc.logging.minloglevel = 0 if self.verbose else 3  # glog: INFO, or FATAL only
        T, H, W = (int(v) for v in frames.shape[:3])
        own = workdir is None
        if own:  # outside the flow: a folder of its own that the caller does not keep
            workdir = tempfile.mkdtemp(prefix="depthsync-colmap-")
        work = Path(workdir)
        work.mkdir(parents=True, exist_ok=True)
        images, db, sparse = work / "images", work / "database.db", work / "sparse"
        K_in = None if intrinsics is None else np.asarray(intrinsics, np.float64)
        seconds: dict[str, float] = {}
        cpu: dict[str, float] = {}  # the process's CPU seconds in each stage (every thread's)
        info: dict[str, Any] = {"settings": {**self.settings(), "speed": self.speed}, "cpu_seconds": cpu}

        def stage(name: str, fn) -> None:
            marker = work / f"{name}.done"
            if marker.is_file():
                done = json.loads(marker.read_text())
                seconds[name], cpu[name] = float(done.get("seconds", 0.0)), float(done.get("cpu_seconds", 0.0))
                return
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            seconds[name], cpu[name] = time.perf_counter() - t0, time.process_time() - c0
            marker.write_text(json.dumps({"seconds": seconds[name], "cpu_seconds": cpu[name]}))

        t0, c0 = time.perf_counter(), time.process_time()
        digests = frame_digests(frames)
        sig = self._signature(H, W, K_in)
        fresh = not (work / "extract.done").is_file()
        prefix = self._prefix(work, digests, sig) if (self.grow and fresh and not own) else None
        if fresh and db.exists():
            db.unlink()  # a database an extraction was killed in: start it again
        camera_id, todo = -1, None
        if prefix is not None:
            import shutil

            tmp = work / ".database.db"
            shutil.copyfile(prefix[0] / "database.db", tmp)
            os.replace(tmp, db)
            camera_id = self._camera_id(db)
            todo = [f"{t:06d}.png" for t in range(prefix[1], T)]
        elif fresh:
            for stale in ("reused.json", "images.done"):
                if (work / stale).is_file():
                    (work / stale).unlink()
        names = self._images(frames, images, None if prefix is None else prefix[0] / "images",
                             0 if prefix is None else prefix[1])
        tmp = work / f".{MANIFEST}"
        tmp.write_text(json.dumps({"signature": sig, "digests": digests}))
        os.replace(tmp, work / MANIFEST)
        seconds["images"], cpu["images"] = time.perf_counter() - t0, time.process_time() - c0
        if (work / "images.done").is_file():  # written before: the seconds of that first write
            done = json.loads((work / "images.done").read_text())
            seconds["images"], cpu["images"] = float(done.get("seconds", 0.0)), float(done.get("cpu_seconds", 0.0))
        else:
            (work / "images.done").write_text(json.dumps({"seconds": seconds["images"], "cpu_seconds": cpu["images"]}))
        before = self._counts(db)
        if prefix is not None:
            (work / "reused.json").write_text(json.dumps({"from": str(prefix[0]), "frames": prefix[1],
                                                          **before}))
        stage("extract", lambda: self._extract(pc, db, images, todo if todo is not None else names, K_in,
                                               camera_id))
        stage("match", lambda: self._match(pc, db))
        if (work / "reused.json").is_file():
            info["reused"] = json.loads((work / "reused.json").read_text())
        info["features"] = self._counts(db)
        failure = None
        start = None
        if info.get("reused") and self.grow_map == "continue":
            start = self._best_model(pc, Path(info["reused"]["from"]) / "sparse")
            info["reused"]["model"] = None if start is None else str(start)
        if not (work / "map.done").is_file():
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                self._map(pc, db, images, sparse, K_in is not None, start)
            except Exception as exc:  # the mappers raise when they find no initial pair: a result, not a crash
                failure = f"the {self.mapper} mapper failed ({' '.join(str(exc).split())})"
            seconds["map"], cpu["map"] = time.perf_counter() - t0, time.process_time() - c0
            (work / "map.done").write_text(json.dumps({"seconds": seconds["map"], "cpu_seconds": cpu["map"],
                                                       "failure": failure}))
        else:
            done = json.loads((work / "map.done").read_text())
            seconds["map"], failure = float(done.get("seconds", 0.0)), done.get("failure")
            cpu["map"] = float(done.get("cpu_seconds", 0.0))
        return self._read(pc, sparse, T, H, W, K_in, seconds, failure, str(work), info)

    @staticmethod
    def _best_model(pc, sparse: Path) -> Path | None:
        """The model folder under ``sparse`` with the most registered images, None without one."""
        best, best_n = None, 0
        for sub in sorted(p for p in sparse.glob("*") if p.is_dir()) if sparse.is_dir() else []:
            if not ((sub / "images.bin").is_file() or (sub / "images.txt").is_file()):
                continue
            n = pc.Reconstruction(str(sub)).num_reg_images()
            if n > best_n:
                best, best_n = sub, n
        return best

    def _read(self, pc, sparse: Path, T: int, H: int, W: int, K_in, seconds, failure, work: str,
              extra: dict[str, Any] | None = None) -> Cameras:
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
                                "workdir": work, "pycolmap": pycolmap_version(), "frames": T, **(extra or {})}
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
