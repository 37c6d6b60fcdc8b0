"""The parameters Prefect records for depthsync's flow runs, with credentials masked.

A flow called from Python (``video``, ``collection``, ``benchmark``) runs with the values it was given;
what Prefect sends to its API is a copy, ``Flow.serialize_parameters(...)``, shown in the UI and kept in
its database. That copy held the run settings as given, so a store URL with credentials in it
(``s3://KEY:SECRET@bucket/...``) or a plugin option named like a secret was stored in clear. Here that
copy goes through ``depthsync_storage.redact.redact_options`` for those flows: the run itself still uses
the real values.

Not for the deployment's flow (``depthsync-collection``): a deployment's worker runs with the parameters
the API holds, so they are what the deployment was given; a deployment's store credentials belong in the
workers' environment, never in its URL (docs/operations.md).
"""
from __future__ import annotations

from typing import Any

from depthsync_storage.redact import redact_options

#: the flows whose recorded parameters are masked: the ones only ever called from Python
REDACTED_FLOWS = frozenset({"video", "collection", "benchmark"})


def install() -> None:
    """Mask the recorded parameters of :data:`REDACTED_FLOWS` (once per process; any flow object of
    those names, ``with_options`` copies included)."""
    from prefect.flows import Flow

    original = Flow.serialize_parameters
    if getattr(original, "_depthsync_redacts", False):
        return

    def serialize_parameters(self: Flow, parameters: dict[str, Any]) -> dict[str, Any]:
        out = original(self, parameters)
        return redact_options(out) if self.name in REDACTED_FLOWS else out

    serialize_parameters._depthsync_redacts = True  # type: ignore[attr-defined]
    serialize_parameters.__doc__ = original.__doc__
    Flow.serialize_parameters = serialize_parameters  # type: ignore[method-assign]
