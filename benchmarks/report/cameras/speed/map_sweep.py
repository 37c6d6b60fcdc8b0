"""Mapping-only variants of COLMAP's global mapper on a finished ``colmap`` workdir (its extraction and matching
reused): wall and CPU seconds, registered frames, ATE / RPE against the ground truth. Run from the checkout::

    python benchmarks/report/cameras/speed/map_sweep.py WORKDIR SEQUENCE FRAMES OUT.json \\
        '{"NAME": {"mapper.OPTION": VALUE, ...}}'

(the issue 42 speed study; what it gave is in benchmarks/report/cameras/README.md, "The cost at 640 px")."""
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap as pc

from depthsync_tasks.evaluation.camera_accuracy import camera_accuracy
from depthsync_tasks.geometry.cameras_io import c2w_from_w2c
from depthsync_tasks.inputs import open_input


def main() -> None:
    pc.logging.minloglevel = 3
    src, seq, frames, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), Path(sys.argv[4])
    variants = json.loads(sys.argv[5])
    gt = np.asarray(open_input(seq, resolution=(96, 128), max_frames=frames).gt_poses, np.float64)
    res = json.loads(out.read_text()) if out.is_file() else {}
    for name, v in variants.items():
        if name in res:
            continue
        work = out.parent / f"map_{name}"
        shutil.rmtree(work, ignore_errors=True)
        (work / "sparse").mkdir(parents=True)
        shutil.copyfile(Path(src) / "database.db", work / "database.db")
        o = pc.GlobalPipelineOptions()
        o.num_threads, o.random_seed = -1, 0
        for k, val in v.items():
            obj = o
            *path, last = k.split(".")
            for p in path:
                obj = getattr(obj, p)
            setattr(obj, last, val)
        t0, c0 = time.perf_counter(), time.process_time()
        recs = pc.global_mapping(work / "database.db", Path(src) / "images", work / "sparse", options=o)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        poses, reg = np.full((frames, 4, 4), np.nan), np.zeros(frames, bool)
        for img in rec.images.values():
            if img.has_pose:
                t = int(Path(img.name).stem)
                M = np.asarray(img.cam_from_world().matrix())
                poses[t], reg[t] = c2w_from_w2c(M[:, :3], M[:, 3]), True
        acc = camera_accuracy(poses, reg, gt)
        res[name] = {"options": v, "wall_s": wall, "cpu_s": cpu, "registered": int(reg.sum()), "ate": acc["ate"],
                     "rpe_trans": acc["rpe_trans"], "gt_step": acc["gt_step"], "points": rec.num_points3D()}
        out.write_text(json.dumps(res, indent=1))
        print(name, res[name], flush=True)


if __name__ == "__main__":
    main()
