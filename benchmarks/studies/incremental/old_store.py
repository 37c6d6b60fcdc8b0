"""A store made by the code before incremental keys, rerun by today's: found again, then grown.

    mkdir -p /tmp/old-depthsync && git archive 4c3ef2c~1 | tar -x -C /tmp/old-depthsync  # the code before
    python -m benchmarks.studies.incremental.old_store /tmp/old-depthsync /tmp/work

Renders a 24-frame synthetic folder, keeps its first 16 frames, runs `baseline` (windows 8/2, 64x64) with
the old code (the editable install's package paths pointed at the old tree, in a child process), reruns it
with today's code (expected: nothing computed, the same stitched key, "not incremental: its decode holds no
frame digests"; an old store's input touched, not changed, is decoded again and so computed once under the new
keys), then grows the folder to 20 and 24 frames (expected: the first growth computes every window
once, under the new keys, saying "earlier results keyed on the whole input"; the second reuses them).
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from benchmarks.common import grow_folder

CHILD = r'''
import json, sys
which, old_tree, folder, store = sys.argv[1:5]
if which == "old":
    import __editable___depthsync_0_1_0_finder as f
    root = str(__import__("pathlib").Path(f.MAPPING["depthsync_flows"]).parent)
    for k, v in list(f.MAPPING.items()):
        f.MAPPING[k] = v.replace(root, old_tree)
from depthsync_flows.settings import RunSettings
from depthsync_flows.video import run_video
from depthsync_tasks.method.presets import get_preset
cfg = get_preset("baseline").override({"window.size": 8, "window.overlap": 2, "scale.lr_mode": "contraction"})
r = run_video(folder, RunSettings(store=store, config=cfg.to_dict(), resolution=[64, 64]).to_dict(), plain=True)
print(json.dumps({"code": which, "frames": r["frames"], "computed": r["computed"], "stitched": r["stitched"],
                  "windows_reused": r.get("windows_reused")}))
'''


def main() -> int:
    old_tree, work = Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve()
    from depthsync_tasks.inputs.synthetic import render_scene

    shutil.rmtree(work, ignore_errors=True)
    full, folder, store = work / "full", work / "capture", work / "store.zarr"
    render_scene(seed=2, num_frames=24, height=64, width=64).write_folder(full)
    for which, n in (("old", 16), ("new", 16), ("new", 20), ("new", 24)):
        grow_folder(full, folder, n)
        p = subprocess.run([sys.executable, "-c", CHILD, which, str(old_tree), str(folder), str(store)],
                           capture_output=True, text=True)
        if p.returncode != 0:
            sys.exit(p.stderr[-3000:])
        print(p.stdout.strip().splitlines()[-1], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
