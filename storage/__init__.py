"""Zarr layout of depthsync stores (import name ``depthsync_storage``).

``DepthStore.open(url)`` opens a store (a local folder or an fsspec URL); ``store.video(id)``
gives a :class:`VideoGroup` whose writes set a completion record after the data and whose
readers treat anything without a matching record as absent. ``layout`` holds the names.
"""
from depthsync_storage import layout
from depthsync_storage.store import DepthStore, StoreError, VideoGroup, VideoInUse, dumps, json_safe, normalise_url

__all__ = ["DepthStore", "StoreError", "VideoGroup", "VideoInUse", "dumps", "json_safe", "layout", "normalise_url"]
