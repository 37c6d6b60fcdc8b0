"""Issue #40, finding 5: the lock files of a local store cannot be turned against its user.

* a lock file planted as a symbolic link is refused with one line, and the file it points to is
  left as it was (it used to be truncated and overwritten with the holder record);
* lock files are created 0600 (the locks folder 0700 when the run creates it), and an older
  world-readable lock file of this user is narrowed to 0600, so another local user can neither open
  it nor hold its ``flock`` (a read-only descriptor is enough for ``flock``);
* a store reached through a symbolic link takes the same lock as through its real path.
"""
from __future__ import annotations

import os
import stat
import subprocess
import sys

import pytest
from depthsync_storage import DepthStore, StoreError, VideoInUse
from depthsync_storage import lock as _lock


def _store(tmp_path):
    s = DepthStore.open(str(tmp_path / "s.zarr"))
    return s, s.claim_video("clip", str(tmp_path / "clip.mp4"))


def test_a_planted_symlink_lock_file_is_refused_and_its_target_kept(tmp_path):
    s, vid = _store(tmp_path)
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me\n")
    locks = tmp_path / "s.zarr.locks"
    locks.mkdir(exist_ok=True)
    link = locks / f"{vid}.lock"
    if link.exists() or link.is_symlink():
        link.unlink()
    link.symlink_to(victim)
    with pytest.raises(StoreError) as err:
        with s.lock_video(vid, timeout=0):
            pass
    msg = str(err.value)
    assert "\n" not in msg and "symbolic link" in msg and str(link) in msg, msg
    assert victim.read_text() == "keep me\n"
    assert not s.video_in_use(vid)  # asking who holds it neither follows the link nor fails
    assert victim.read_text() == "keep me\n"


def test_lock_files_are_private_and_the_folder_too(tmp_path):
    s, vid = _store(tmp_path)
    locks = tmp_path / "s.zarr.locks"
    with s.lock_video(vid, timeout=0):
        mode = stat.S_IMODE(os.stat(locks / f"{vid}.lock").st_mode)
        assert mode == 0o600, oct(mode)
    assert stat.S_IMODE(os.stat(locks).st_mode) == 0o700
    assert stat.S_IMODE(os.stat(locks / "claim.lock").st_mode) == 0o600


def test_an_old_world_readable_lock_file_is_narrowed(tmp_path):
    s, vid = _store(tmp_path)
    path = tmp_path / "s.zarr.locks" / f"{vid}.lock"
    path.parent.mkdir(exist_ok=True)
    path.write_text("")
    os.chmod(path, 0o644)
    with s.lock_video(vid, timeout=0):
        pass
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to act as a second local user")
def test_another_local_user_cannot_hold_the_lock():
    """As ``nobody``, open the lock file read-only and ``flock`` it (what blocked a video for ever).
    The store lies in a folder every user can reach (pytest's own folders are private)."""
    import shutil
    import tempfile
    from pathlib import Path

    base = Path(tempfile.mkdtemp(prefix="depthsync-lock-", dir="/tmp"))
    try:
        os.chmod(base, 0o755)
        s, vid = _store(base)
        with s.lock_video(vid, timeout=0):
            pass
        path = base / "s.zarr.locks" / f"{vid}.lock"
        os.chmod(path.parent, 0o755)  # even with the folder open to all, the file itself is private
        _as_nobody_flock(path)
    finally:
        shutil.rmtree(base, ignore_errors=True)


def _as_nobody_flock(path):
    code = ("import fcntl, os, sys\n"
            "os.setgid(65534); os.setuid(65534)\n"
            "try:\n"
            f"    fd = os.open({str(path)!r}, os.O_RDONLY)\n"
            "except PermissionError:\n"
            "    sys.exit(3)\n"
            "fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)\n"
            "sys.exit(0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 3, (r.returncode, r.stderr)


def test_a_store_reached_through_a_symlink_takes_the_same_lock(tmp_path):
    s, vid = _store(tmp_path)
    alias = tmp_path / "alias.zarr"
    alias.symlink_to(tmp_path / "s.zarr")
    other = DepthStore.open(str(alias))
    assert other.video_lock(vid).path == s.video_lock(vid).path
    with s.lock_video(vid, timeout=0):
        assert other.video_in_use(vid)
        with pytest.raises(VideoInUse):
            with other.lock_video(vid, timeout=0):
                pass
    assert _lock.lock_dir(str(alias)) == _lock.lock_dir(str(tmp_path / "s.zarr"))
