"""Zarr layout of depthsync stores (import name ``depthsync_storage``)."""
