"""Bringing a node's files to the disk before its completion record is set (``VideoGroup._finish``): one
``syncfs(2)`` of the filesystem where it is known to write everything, else an fsync of every file and
folder."""
from __future__ import annotations

import ctypes
import os
import sys
from typing import Any


def fsync(path: str) -> None:
    """Flush a file or a folder to the disk; a filesystem that cannot (``EINVAL``, a folder on some
    systems) is passed over."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_tree(folder: str, skip: str) -> None:
    """Flush every file under ``folder`` but ``skip`` (a node's own ``zarr.json``, its record), then its
    sub-folders, deepest first (their entries name the files): :func:`flush_node`'s fallback."""
    for here, _, files in os.walk(folder, topdown=False):
        for name in files:
            path = os.path.join(here, name)
            if path != skip:
                fsync(path)
        if here != folder:
            fsync(here)


def libc_syncfs() -> Any:
    """libc's ``syncfs(2)`` (Linux since 2.6.39, glibc 2.14), or None where there is none (macOS, Windows)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).syncfs
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = [ctypes.c_int], ctypes.c_int
    return fn


#: ``syncfs(2)``, or None: :func:`flush_node` then flushes file by file
SYNCFS = libc_syncfs()
#: filesystems whose ``syncfs`` writes every dirty inode and commits their journal (or has nothing to write:
#: tmpfs; overlay: its upper filesystem's); on any other (a FUSE or network mount, whose syncfs may return
#: before the data is where fsync would put it) the store fsyncs file by file
SYNCFS_FILESYSTEMS = frozenset({"ext2", "ext3", "ext4", "xfs", "btrfs", "f2fs", "zfs", "tmpfs", "overlay"})
_fs_kinds: dict[int, str | None] = {}


def fs_kind(folder: str) -> str | None:
    """The type of the filesystem that holds ``folder`` (``/proc/self/mountinfo``'s line of its device), or None."""
    try:
        dev = os.stat(folder).st_dev
    except OSError:
        return None
    if dev not in _fs_kinds:
        kind, want = None, f"{os.major(dev)}:{os.minor(dev)}"
        try:
            with open("/proc/self/mountinfo", encoding="utf-8", errors="replace") as f:
                for line in f:
                    left, sep, right = line.partition(" - ")
                    fields = left.split()
                    if sep and len(fields) > 2 and fields[2] == want and right.split():
                        kind = right.split()[0]
                        break
        except OSError:
            pass
        _fs_kinds[dev] = kind
    return _fs_kinds[dev]


def syncfs(folder: str) -> bool:
    """One ``syncfs(2)`` of the filesystem that holds ``folder``; False where there is none, the filesystem is
    not one of :data:`SYNCFS_FILESYSTEMS`, or the call fails."""
    if SYNCFS is None or fs_kind(folder) not in SYNCFS_FILESYSTEMS:
        return False
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return False
    try:
        return SYNCFS(fd) == 0
    finally:
        os.close(fd)


def flush_node(folder: str, skip: str) -> None:
    """Bring every file and sub-folder under ``folder`` to the disk before a record is set: one ``syncfs(2)``
    of its filesystem, else (no syncfs, or it failed) an fsync of each file but ``skip``, then of each
    sub-folder (:func:`fsync_tree`).

    One syncfs keeps the guarantee of the per-file pass: on Linux it returns after all of the filesystem's
    dirty data and metadata are written (``syncfs(2)``: "sync() or
    syncfs() provide the same guarantees as fsync() called on every file in the system or filesystem
    respectively"; since Linux 5.8 it also reports a writeback error), which includes every chunk file of
    the node, the folders that name them and the node's own metadata (on the filesystems where that holds:
    :data:`SYNCFS_FILESYSTEMS`). It flushes other writers' dirty data of the same filesystem too, which
    costs this call the time to write it; a node
    of many chunk files (a decode: about 9 files and folders a frame) pays one call instead of one
    journal commit per file. The record is still written after it and fsynced on its own, then the
    folders that name it (:meth:`VideoGroup._finish`)."""
    if not syncfs(folder):
        fsync_tree(folder, skip)
