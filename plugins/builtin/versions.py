"""Versions of the built-in components, importable without their (heavy) libraries, so that
building the registry does not import diffusers. Bump a version whenever its component's output
changes: it is part of every cache key that uses the component."""

TOY_SVD_VERSION = "1.0"
DEPTHCRAFTER_VERSION = "1.0"
