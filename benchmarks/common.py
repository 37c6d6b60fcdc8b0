"""What the benchmark tools and studies share: the shared data folder, its evaluation sequences, and
writing a result as JSON."""
from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

#: 7-Scenes RedKitchen's camera (its frames carry no intrinsics of their own)
SEVEN_SCENES_K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])

#: the sequences :func:`load_sequence` knows: name -> what it is
SEQUENCES = {
    "7scenes": "7-Scenes RedKitchen (evaluation only, never trained on)",
    "tum": "TUM fr1_rpy (used in training the shipped weights)",
    "sun3d1": "SUN3D MIT 76 studyroom fragment 1 (the training runs' validation, held out of training)",
    "sun3d2": "SUN3D MIT 76 studyroom fragment 2 (the training runs' validation, held out of training)",
}


def data_root(explicit: str | None, tool: str) -> Path:
    """The shared data folder: ``explicit`` (``--data-root``) or the first of
    ``depthsync_tasks.inputs.shared_data.data_root_candidates``; exits with a message naming
    ``tool`` when there is none."""
    from depthsync_tasks.inputs.shared_data import find_data_root

    root = find_data_root(explicit)
    if root is None or not root.exists():
        raise SystemExit(f"{tool}: cannot find the shared data folder"
                         f"{f' {root}' if root else ''}; pass --data-root")
    return root


def load_sequence(name: str, root: Path, frames: int):
    """The first ``frames`` frames of one of :data:`SEQUENCES` under ``root`` (a training-reader sequence:
    RGB, depth, intrinsics, poses)."""
    from depthsync_tasks.training import read_frames_folder, read_tum

    if name == "7scenes":
        return read_frames_folder(root / "7scenes_redkitchen", max_frames=frames, intrinsics=SEVEN_SCENES_K)
    if name == "tum":
        return read_tum(root / "tum_fr1_rpy", max_frames=frames)
    if name in ("sun3d1", "sun3d2"):
        return read_frames_folder(root / "train" / "sun3d_mit_76_studyroom" / f"fragment-{name[-1]}-rgbd-frames",
                                  max_frames=frames)
    raise ValueError(f"unknown sequence {name!r}; expected one of {', '.join(SEQUENCES)}")


def write_json(path: str | Path, doc: Any, indent: int = 1, **dump_options: Any) -> Path:
    """Write ``doc`` as JSON to ``path`` (its folder created), ending with a newline."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=indent, **dump_options) + "\n")
    return path


def require_folders(parser: argparse.ArgumentParser, items: list[tuple[str | None, str]]) -> None:
    """Each ``(path, flag)`` given (not None) is a folder, else the parser's error naming the flag."""
    for path, what in items:
        if path is not None and not os.path.isdir(path):
            parser.error(f"{what} {path!r}: no such folder")


def parse_sets(parser: argparse.ArgumentParser, items: list[str], example: str) -> dict:
    """``--set KEY=JSON`` items as a dict; a value that is not JSON is the parser's error (``example`` shows one)."""
    out = {}
    for kv in items:
        k, _, v = kv.partition("=")
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            parser.error(f"--set {kv!r}: the value must be JSON (e.g. {example})")
    return out


def grow_folder(full: str | Path, folder: str | Path, n: int) -> None:
    """``folder`` holds the first ``n`` frames of the generic-format folder ``full`` (colour, depth, poses), as a
    capture that goes on writes them: files already there are left as they are (their mtimes are part of the
    input's fingerprint), and ``poses.txt`` is rewritten only when its first ``n`` lines differ."""
    full, folder = Path(full), Path(folder)
    for sub in ("rgb", "depth"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
        for f in sorted((full / sub).iterdir())[:n]:
            if not (folder / sub / f.name).exists():
                shutil.copy2(f, folder / sub / f.name)
    for name in ("intrinsics.txt", "meta.json"):
        if not (folder / name).exists():
            shutil.copy2(full / name, folder / name)
    poses = "\n".join((full / "poses.txt").read_text().splitlines()[:n]) + "\n"
    if not (folder / "poses.txt").exists() or (folder / "poses.txt").read_text() != poses:
        (folder / "poses.txt").write_text(poses)
