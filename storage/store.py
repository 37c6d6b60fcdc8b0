"""Reading and writing a depthsync store: a Zarr 3 hierarchy in a local folder or at any fsspec URL.

See ``depthsync_storage.layout`` for the names and the completion-record protocol. Only this
module touches ``zarr``; the flows call :class:`DepthStore` and :class:`VideoGroup`.
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import os
from typing import Any, Iterable

import numpy as np
import zarr
from depthsync_storage import layout
from zarr.codecs import ZstdCodec

#: the compressor of every array
COMPRESSORS = (ZstdCodec(level=3),)


class StoreError(ValueError):
    """The store cannot be opened or does not hold what was asked for; the message names both."""


def normalise_url(url: str | os.PathLike[str]) -> str:
    """A local path made absolute (so Dask workers find it), or an fsspec URL unchanged."""
    text = os.fspath(url)
    if "://" in text and not text.startswith("file://"):
        return text
    if text.startswith("file://"):
        text = text[len("file://") :]
    return os.path.abspath(os.path.expanduser(text))


def is_local(url: str) -> bool:
    return "://" not in url


def json_safe(obj: Any) -> Any:
    """Attributes as plain JSON: numpy scalars to numbers, tuples to lists, NaN/inf to None."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.generic,)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    if hasattr(obj, "item") and callable(obj.item):  # torch scalars
        return json_safe(obj.item())
    return str(obj)


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


class DepthStore:
    """A store: one group per video under the root group.

    ``DepthStore.open("results.zarr")`` (a folder, created when absent) or
    ``DepthStore.open("s3://bucket/results.zarr")`` (any fsspec URL; ``memory://`` for tests).
    """

    def __init__(self, root: zarr.Group, url: str, read_only: bool = False):
        self.root = root
        self.url = url
        self.read_only = read_only

    @classmethod
    def open(cls, url: str | os.PathLike[str], mode: str = "a") -> "DepthStore":
        """Open (``mode="a"``, created when absent) or open read-only (``mode="r"``)."""
        norm = normalise_url(url)
        if mode == "r":
            if is_local(norm) and not os.path.isdir(norm):
                raise StoreError(f"store {os.fspath(url)!r}: no such folder; expected a depthsync Zarr store")
            try:
                root = zarr.open_group(store=norm, mode="r")
            except Exception as exc:  # not a zarr group
                raise StoreError(f"store {os.fspath(url)!r}: not a Zarr group ({exc})") from None
            if root.metadata.zarr_format != 3:
                raise StoreError(f"store {os.fspath(url)!r}: Zarr format {root.metadata.zarr_format}, expected 3")
            return cls(root, norm, read_only=True)
        if is_local(norm):
            parent = os.path.dirname(norm) or "."
            if not os.path.isdir(parent):
                raise StoreError(f"store {os.fspath(url)!r}: parent folder {parent!r} does not exist")
            if os.path.exists(norm) and not os.path.isdir(norm):
                raise StoreError(f"store {os.fspath(url)!r}: is a file; expected a folder (a Zarr store)")
        try:
            root = zarr.open_group(store=norm, mode="a", zarr_format=3)
        except Exception as exc:
            raise StoreError(f"store {os.fspath(url)!r}: cannot open as a Zarr 3 group ({exc})") from None
        if "layout_version" not in root.attrs:
            root.attrs.update({"depthsync_store": True, "layout_version": layout.LAYOUT_VERSION})
        return cls(root, norm)

    # ------------------------------------------------------------------ videos
    def video_ids(self) -> list[str]:
        """The ids of the video groups, sorted."""
        ids = []
        for name, node in self.root.members():
            if isinstance(node, zarr.Group) and "source" in node.attrs:
                ids.append(name)
        return sorted(ids)

    def has_video(self, video_id: str) -> bool:
        return video_id in self.video_ids()

    def video(self, video_id: str) -> "VideoGroup":
        try:
            node = self.root[video_id]
        except KeyError:
            raise StoreError(
                f"store {self.url!r} has no video {video_id!r}; it has {', '.join(self.video_ids()) or 'none'}"
            ) from None
        if not isinstance(node, zarr.Group):
            raise StoreError(f"store {self.url!r}: {video_id!r} is not a video group")
        return VideoGroup(node, self.url, video_id)

    def claim_video(self, name: str, source: str, kind: str = "", taken: Iterable[str] = ()) -> str:
        """The id of the video group for input ``source`` named ``name``, created when absent.

        The id is ``name`` sanitised; when a group of that id already belongs to another source (or
        the id is in ``taken``), a short hash of the source is appended. The same source always
        gets the same id back, which is what makes a rerun find its earlier results.
        """
        base = layout.sanitise_name(name)
        taken = set(taken)
        for candidate in (base, layout.disambiguate(base, source)):
            if candidate in taken:
                continue
            existing = self._group_or_none(candidate)
            if existing is None:
                if self.read_only:
                    raise StoreError(f"store {self.url!r} is read-only; cannot add video {candidate!r}")
                g = self.root.create_group(candidate, overwrite=True)
                g.attrs.update(
                    {"name": name, "source": source, "kind": kind, "layout_version": layout.LAYOUT_VERSION,
                     "created": _now()}
                )
                return candidate
            if existing.attrs.get("source") == source:
                return candidate
        raise StoreError(f"store {self.url!r}: cannot find a free video id for {source!r} (tried {base!r})")

    def _group_or_none(self, name: str) -> zarr.Group | None:
        try:
            node = self.root[name]
        except KeyError:
            return None
        return node if isinstance(node, zarr.Group) else None


class VideoGroup:
    """The group of one video: typed reads and writes with completion records."""

    def __init__(self, group: zarr.Group, store_url: str, video_id: str):
        self.group = group
        self.store_url = store_url
        self.video_id = video_id

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.group.attrs)

    # ------------------------------------------------------------------ records
    def node(self, path: str) -> zarr.Array | zarr.Group | None:
        """The array or group at ``path`` (relative to the video), or None when absent/unreadable."""
        try:
            return self.group[path]
        except Exception:  # absent, or metadata half-written by a killed writer
            return None

    def record(self, path: str) -> dict[str, Any] | None:
        """The attributes of ``path`` when it carries a completion record, else None."""
        node = self.node(path)
        if node is None:
            return None
        attrs = dict(node.attrs)
        return attrs if attrs.get("complete") is True else None

    def is_complete(self, path: str, cache_key: str) -> bool:
        """Whether ``path`` holds complete data written under ``cache_key``."""
        rec = self.record(path)
        return rec is not None and rec.get("cache_key") == cache_key

    def children(self, path: str) -> list[str]:
        """Names of the members of the group at ``path`` (empty when absent)."""
        node = self.node(path)
        if not isinstance(node, zarr.Group):
            return []
        return sorted(name for name, _ in node.members())

    # ------------------------------------------------------------------ writing
    def _parent(self, path: str) -> tuple[zarr.Group, str]:
        parts = path.strip("/").split("/")
        g = self.group
        for p in parts[:-1]:
            g = g.require_group(p)
        return g, parts[-1]

    def _create_array(self, parent: zarr.Group, name: str, data: np.ndarray, attrs: dict[str, Any]) -> zarr.Array:
        data = np.ascontiguousarray(data)
        dims = layout.DIMS.get(name)
        if dims is not None and len(dims) != data.ndim:
            raise ValueError(f"array {name!r} must have {len(dims)} dimensions {dims}, got shape {data.shape}")
        meta = {"units": layout.UNITS.get(name, "")}
        meta.update(attrs)
        arr = parent.create_array(
            name,
            shape=data.shape,
            chunks=layout.chunks_for(name, data.shape),
            dtype=data.dtype,
            compressors=COMPRESSORS,
            dimension_names=dims,
            attributes=json_safe(meta),
            overwrite=True,
        )
        if data.size:
            arr[...] = data
        return arr

    @staticmethod
    def _finish(node: zarr.Array | zarr.Group, cache_key: str) -> None:
        # the completion record, written last: one atomic rewrite of the node's zarr.json
        node.attrs.update({"complete": True, "cache_key": cache_key, "completed_at": _now()})

    def write_array(self, path: str, data: np.ndarray, *, cache_key: str, attrs: dict[str, Any] | None = None) -> None:
        """Write one array (replacing whatever was there) and then its completion record."""
        parent, name = self._parent(path)
        a = dict(attrs or {})
        a.update({"complete": False, "cache_key": cache_key})
        arr = self._create_array(parent, name, np.asarray(data), a)
        self._finish(arr, cache_key)

    def write_group(
        self,
        path: str,
        arrays: dict[str, np.ndarray],
        *,
        cache_key: str,
        attrs: dict[str, Any] | None = None,
        array_attrs: dict[str, dict[str, Any]] | None = None,
    ) -> None:
        """Write a group of arrays (replacing the group) and then the group's completion record.

        With ``arrays={}`` this writes a record only (metrics, an absent normal map).
        """
        parent, name = self._parent(path)
        a = dict(attrs or {})
        a.update({"complete": False, "cache_key": cache_key})
        g = parent.create_group(name, overwrite=True, attributes=json_safe(a))
        for arr_name, data in arrays.items():
            self._create_array(g, arr_name, np.asarray(data), dict((array_attrs or {}).get(arr_name, {})))
        self._finish(g, cache_key)

    def create_array(
        self, path: str, shape: tuple[int, ...], dtype: Any, *, cache_key: str, attrs: dict[str, Any] | None = None
    ) -> zarr.Array:
        """Pre-size an array (replacing whatever was there) for a writer that fills it in parts;
        call :meth:`finish` with the same ``cache_key`` once every part is written."""
        parent, name = self._parent(path)
        dims = layout.DIMS.get(name)
        if dims is not None and len(dims) != len(shape):
            raise ValueError(f"array {name!r} must have {len(dims)} dimensions {dims}, got shape {tuple(shape)}")
        meta = {"units": layout.UNITS.get(name, "")}
        meta.update(attrs or {})
        meta.update({"complete": False, "cache_key": cache_key})
        return parent.create_array(
            name,
            shape=tuple(shape),
            chunks=layout.chunks_for(name, tuple(shape)),
            dtype=dtype,
            compressors=COMPRESSORS,
            dimension_names=dims,
            attributes=json_safe(meta),
            overwrite=True,
        )

    def finish(self, path: str, cache_key: str, attrs: dict[str, Any] | None = None) -> None:
        """Set the completion record of ``path`` (after all its data is written)."""
        node = self.node(path)
        if node is None:
            raise StoreError(f"store {self.store_url!r}, video {self.video_id!r}: nothing at {path!r} to finish")
        if attrs:
            node.attrs.update(json_safe(attrs))
        self._finish(node, cache_key)

    def invalidate(self, path: str) -> None:
        """Drop the completion record of ``path`` (its data is overwritten by the next writer)."""
        node = self.node(path)
        if node is not None:
            node.attrs.update({"complete": False})

    # ------------------------------------------------------------------ reading
    def read(self, path: str, frames: slice | None = None) -> np.ndarray:
        """The array at ``path`` (only ``frames`` along axis 0 when given); ``StoreError`` naming
        it when absent."""
        node = self.node(path)
        if not isinstance(node, zarr.Array):
            raise StoreError(f"store {self.store_url!r}, video {self.video_id!r}: no array {path!r}")
        if node.size == 0:
            return np.zeros(node.shape, dtype=node.dtype)
        return node[frames] if frames is not None else node[...]

    def read_attrs(self, path: str) -> dict[str, Any]:
        node = self.node(path)
        if node is None:
            raise StoreError(f"store {self.store_url!r}, video {self.video_id!r}: nothing at {path!r}")
        return dict(node.attrs)

    def shape(self, path: str) -> tuple[int, ...]:
        node = self.node(path)
        if not isinstance(node, zarr.Array):
            raise StoreError(f"store {self.store_url!r}, video {self.video_id!r}: no array {path!r}")
        return tuple(node.shape)


def dumps(obj: Any) -> str:
    """Canonical JSON text of an attribute value (for ``config_json``)."""
    return json.dumps(json_safe(obj), sort_keys=True)
