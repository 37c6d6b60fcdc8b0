"""``depthsync run --follow --export mp4|npz|png16``: files that grow while the input is followed.

After each run of the follow loop (``flows.follow``) the stitched frames that no later frame changes
(those before the next window's overlap: ``Step.final_frames``) are appended to live files in one
folder per video, ``<export dir>/<video>.following/``:

- ``<video>_depth.mp4``: a fragmented mp4 (``empty_moov``, a fragment per frame, flushed as written),
  which players open and play while it is written (every frame but the last one encoded): the
  colour-mapped depth beside the RGB and its colour bar;
- ``<video>_png16/NNNNNN.png``: one 16-bit PNG per frame, ``depth.json`` beside them;
- ``<video>_depth_npz/AAAAAA-BBBBBB.npz``: each run's new frames (``depth``, ``disparity``, ``frames``).

The folder's name says the export is not complete, and ``follow.json`` in it (rewritten last, after
each run's files) says how many frames it holds and with which values. The live files hold relative
depth at the processing resolution, converted with values fixed at the first run that had final frames
(recorded in ``follow.json``): the depth's floor from the largest disparity of those frames, the png16
scale from their largest depth, the mp4's colour range from their 2nd-98th percentiles. An export of
the finished result needs the whole video for those (``depthsync export``: the maximum disparity and
the percentiles of all frames), so when following ends the run's exports are written by the ordinary
export code (``flows.export``, exactly what ``depthsync export`` writes for the finished result, under
the final names, each renamed into place) and the ``.following`` folder is then removed. A killed
follow leaves only the ``.following`` folder (no file under an export's final name); a rerun with
``--follow --export`` goes on appending to it (the mp4 is written again from the first frame: an mp4
cannot be reopened for appending), and one whose settings, resolution or first frames (their digests)
differ starts it again.

``--align-to-gt`` and ``--anchors`` (metric values fitted on all frames) and ``exr``, ``ply`` and
``cameras`` have no live files: they are written once, at the end.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Callable

import numpy as np

#: the formats appended while following
LIVE_FORMATS = ("mp4", "npz", "png16")
#: the live folder's suffix (beside the final exports)
SUFFIX = ".following"
STATE = "follow.json"


def _log():
    from depthsync_flows.tasks.runlog import log

    return log()


def live_folder(out: str, video: str) -> Path:
    return Path(out) / f"{video}{SUFFIX}"


class LiveExport:
    """The live files of one ``run --follow`` (see the module): :meth:`step` after each run of the loop,
    :meth:`close` when the loop ends (kept), :meth:`remove` once the final exports are written."""

    def __init__(self, out: str, formats: list[str], say: Callable[[str], None] | None = None):
        self.out = out
        self.say = say or (lambda line: _log().info("%s", line))  # one line per run (the command line: stderr)
        self.formats = [f for f in dict.fromkeys(formats) if f in LIVE_FORMATS]
        self.video: str | None = None
        self.state: dict[str, Any] | None = None
        self._mp4 = None  # the open fragmented mp4 (this process's)

    # ------------------------------------------------------------------ the loop's side
    def step(self, step: Any, result: dict[str, Any]) -> None:
        """Append the frames of ``result`` (a run of the loop) that are final and not yet written."""
        if not self.formats or step.last:  # the last run: the final exports are written from the store
            return
        from depthsync_storage import DepthStore

        v = DepthStore.open(result["store"], mode="r").video(result["video"])
        stitched = result["stitched"]
        n = int(step.final_frames)
        if self.state is None:
            self._start(v, result)
        st = self.state
        a = int(st["frames"])
        if n <= a:
            return
        if st.get("conversion") is None:
            st.update(self._values(v, stitched, a, n))
        convert = self._convert(st)
        rgb_path = self._frames_path(v, stitched)
        folder = live_folder(self.out, result["video"])
        video = result["video"]
        for s in range(a, n, 16):
            e = min(n, s + 16)
            disp = np.asarray(v.read(f"{stitched}/disparity", slice(s, e)), np.float32)
            depth, disp = convert(disp)
            if "png16" in self.formats:
                self._png16(folder / f"{video}_png16", s, depth)
            if "mp4" in self.formats:
                self._mp4_write(folder, video, v, stitched, rgb_path, s, depth)
        if "npz" in self.formats:
            self._npz(folder / f"{video}_depth_npz", v, stitched, a, n, convert)
        st["frames"], st["stitched"], st["frames_key"] = n, stitched, frames_key(v, stitched, n)
        self._save()
        self.say(f"export: following: frames 0-{n - 1} in {folder}")

    def _start(self, v: Any, result: dict[str, Any]) -> None:
        """The state of the video's live folder: the one of before when it fits this run, else a new one."""
        self.video = result["video"]
        folder = live_folder(self.out, self.video)
        h, w = (int(x) for x in v.shape(f"{result['stitched']}/disparity")[1:])
        want = {"video": self.video, "windows_set": result["internals"]["windows_set"], "resolution": [h, w],
                "formats": self.formats}
        old = None
        try:
            old = json.loads((folder / STATE).read_text())
        except (OSError, ValueError):
            pass
        if old is not None and all(old.get(k) == val for k, val in want.items()) and int(old.get("frames", 0)) > 0 \
                and old.get("frames_key") == frames_key(v, result["stitched"], int(old["frames"])):
            self.state = old
            self._trim(folder)
            self.say(f"export: following: going on from frame {old['frames']} in {folder}")
            return
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        self.state = {**want, "frames": 0, "conversion": None, "complete": False,
                      "what": "frames appended while following; not the finished export (written under the final "
                              "names when following ends, then this folder is removed)"}
        self._save()

    def _trim(self, folder: Path) -> None:
        """What a killed run wrote after its last ``follow.json``: png16 and npz files past ``frames``; the mp4
        is written again (from frame 0) by this process."""
        n = int(self.state["frames"])
        video = self.state["video"]
        png = folder / f"{video}_png16"
        if png.is_dir():
            for p in png.glob("*.png"):
                if p.stem.isdigit() and int(p.stem) >= n:
                    p.unlink()
        npz = folder / f"{video}_depth_npz"
        if npz.is_dir():
            for p in npz.glob("*.npz"):
                a, _, b = p.stem.partition("-")
                if not (a.isdigit() and b.isdigit()) or int(b) > n:
                    p.unlink()
        (folder / f"{video}_depth.mp4").unlink(missing_ok=True)
        self.state["mp4_frames"] = 0

    def _values(self, v: Any, stitched: str, a: int, n: int) -> dict[str, Any]:
        """The live conversion, fixed from frames ``[a, n)`` (the first run with final frames)."""
        from depthsync_tasks.outputs import exports as X

        srec = v.read_attrs(stitched)
        conv = srec.get("conversion") or {}
        shift, min_disp = float(conv.get("shift", 0.0)), float(conv.get("min_disparity", 0.01))
        dmax = float(np.max(np.asarray(v.read(f"{stitched}/disparity", slice(a, n)), np.float32)))
        convert = X.relative_depth(dmax, shift, min_disp)
        stats, top = X.OrderStats(), 0.0
        depth = [convert(np.asarray(v.read(f"{stitched}/disparity", slice(s, min(n, s + 16))), np.float32))[0]
                 for s in range(a, n, 16)]
        for d in depth:
            top = max(top, float(np.max(np.where(np.isfinite(d), d, 0.0))) if d.size else 0.0)
            stats.add(d)
        stats.want(percentiles=(2.0, 98.0))
        for d in depth:
            stats.refine(d)
        vmin, vmax = stats.robust_range()
        return {"conversion": {"formula": "depth = 1 / max(disparity + shift, min_disparity * max_disparity)",
                               "max_disparity": dmax, "shift": shift, "min_disparity": min_disp,
                               "from_frames": [a, n]},
                "png16_scale": X.png16_scale_for_max(top, False), "mp4_range": [vmin, vmax],
                "fps": float(((v.read_attrs(self._frames_path(v, stitched)).get("ref") or {}).get("fps")) or 30.0)}

    @staticmethod
    def _convert(st: dict[str, Any]):
        from depthsync_tasks.outputs import exports as X

        c = st["conversion"]
        return X.relative_depth(float(c["max_disparity"]), float(c["shift"]), float(c["min_disparity"]))

    @staticmethod
    def _frames_path(v: Any, stitched: str) -> str:
        from depthsync_flows.tasks.store import stitch_decoded_path
        from depthsync_storage import layout

        return stitch_decoded_path(v, stitched, layout.FRAMES)

    # ------------------------------------------------------------------ the formats
    def _png16(self, folder: Path, start: int, depth: np.ndarray) -> None:
        import cv2

        folder.mkdir(parents=True, exist_ok=True)
        scale = float(self.state["png16_scale"])
        for i, f in enumerate(np.asarray(depth, np.float64)):
            q = np.where(np.isfinite(f) & (f > 0), np.clip(np.round(f * scale), 0, 65535), 0).astype(np.uint16)
            path = folder / f"{start + i:06d}.png"
            if not cv2.imwrite(str(path), q):
                raise OSError(f"{path}: OpenCV could not write the PNG")
        side = {"scale": scale, "meaning": "value / scale = relative depth; 0 = invalid", "frames": start + len(depth),
                "values": "relative, fixed while following (follow.json's conversion); not the finished export"}
        tmp = folder / ".depth.json.tmp"
        tmp.write_text(json.dumps(side, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, folder / "depth.json")

    def _npz(self, folder: Path, v: Any, stitched: str, a: int, n: int, convert) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        disp = np.asarray(v.read(f"{stitched}/disparity", slice(a, n)), np.float32)
        depth, disp = convert(disp)
        tmp = folder / f".{a:06d}-{n:06d}.tmp.npz"
        np.savez_compressed(tmp, depth=depth, disparity=disp, frames=np.arange(a, n))
        os.replace(tmp, folder / f"{a:06d}-{n:06d}.npz")

    def _mp4_write(self, folder: Path, video: str, v: Any, stitched: str, rgb_path: str, start: int,
                   depth: np.ndarray) -> None:
        """Encode frames ``start..`` (the mp4 of this process begins at frame 0: earlier frames first)."""
        from depthsync_tasks.outputs import exports as X

        st = self.state
        vmin, vmax = (float(x) for x in st["mp4_range"])
        if self._mp4 is None:
            from depthsync_tasks.outputs.visualize import VideoWriter

            self._mp4 = VideoWriter(folder / f"{video}_depth.mp4", float(st["fps"]), live=True)
            st["mp4_frames"] = 0
            convert = self._convert(st)
            for s in range(0, start, 16):  # a resumed follow: the frames of before, again
                e = min(start, s + 16)
                d, _ = convert(np.asarray(v.read(f"{stitched}/disparity", slice(s, e)), np.float32))
                self._mp4.write(X.depth_colour_frames(d, v.read(rgb_path, slice(s, e)), vmin, vmax, "rel."))
        e = start + len(depth)
        self._mp4.write(X.depth_colour_frames(depth, v.read(rgb_path, slice(start, e)), vmin, vmax, "rel."))
        st["mp4_frames"] = e

    # ------------------------------------------------------------------ the end
    def _save(self) -> None:
        folder = live_folder(self.out, self.state["video"])
        tmp = folder / f".{STATE}.tmp"
        tmp.write_text(json.dumps(self.state, indent=1, sort_keys=True) + "\n")
        os.replace(tmp, folder / STATE)

    def close(self) -> None:
        """Close the live mp4 (its last fragment written); the folder is kept."""
        if self._mp4 is not None:
            mp4, self._mp4 = self._mp4, None
            if mp4.frames:  # opened at its first frame
                mp4.close()

    def remove(self, video: str) -> None:
        """The finished exports are written: the live folder of ``video`` goes."""
        self.close()
        folder = live_folder(self.out, video)
        if folder.exists():
            shutil.rmtree(folder)


def frames_key(v: Any, stitched: str, n: int) -> str | None:
    """The key of the first ``n`` decoded frames the stitched result was made from (their digests, see
    ``tasks.incremental``), so that a resumed follow keeps live frames only of the same input frames; None
    for a decode without digests."""
    from depthsync_flows.tasks import incremental
    from depthsync_flows.tasks.store import stitch_decoded_path

    d = incremental.read_digests(v, stitch_decoded_path(v, stitched, "").rstrip("/"))
    if d is None or len(d) < n:
        return None
    return incremental.chain(np.asarray(d)[:n])[-1]


def live_for(request: dict[str, Any] | None, align_to_gt: bool, anchors: str | None) -> LiveExport | None:
    """The live files of ``run --follow`` for the run's export request (``cli.run.check_export_request``):
    None without a live format, or with metric values (``--align-to-gt``, ``--anchors``: fitted on all frames,
    written at the end only)."""
    if not request or align_to_gt or anchors is not None:
        return None
    live = LiveExport(request["out"], request["formats"])
    return live if live.formats else None
