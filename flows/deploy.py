"""The collection flow as a Prefect deployment on a process work pool.

``depthsync deploy [INPUTS...] --name NAME --pool POOL [run options]`` (or :func:`deploy`) creates
the process work pool when absent and registers the deployment ``depthsync-collection/NAME``
whose default parameters are the run settings the options describe (and the inputs, when given).
A worker started with ``prefect worker start --pool POOL`` picks up its runs; each run executes
:func:`collection_deployment` in a fresh process, which imports this installed module (a module
entrypoint: no image, no code storage, no pull step), so the worker needs the same environment:
depthsync installed, ``PREFECT_API_URL``, the store reachable (and the S3 credentials for an
``s3://`` store).

Retries: a video that fails with a transient I/O error is retried (``collection.IO_RETRIES``,
``collection.is_transient``); bad input is never retried and ends as a failed row. The flow run
itself ends Completed when every video completed and Failed (message naming the failed inputs,
rows as its result) when any did not, so a deployment's failures show in Prefect's UI.
"""
from __future__ import annotations

import contextlib
import os
import sys
from typing import Any

from depthsync_flows import collection
from prefect import flow

#: the name of the deployed flow; deployments are ``depthsync-collection/<name>``
FLOW_NAME = "depthsync-collection"


def _absolute(inputs: list[str]) -> list[str]:
    return [p if "://" in p or (any(c in p for c in "*?[") and not os.path.exists(p)) else os.path.abspath(p)
            for p in inputs]


@flow(name=FLOW_NAME, validate_parameters=False, log_prints=True)
def collection_deployment(inputs: list[str], settings: dict[str, Any], runner: str = "local", batch: int = 0):
    """A deployment run: expand ``inputs`` on the worker, run every video (``runner`` as for
    ``depthsync collection``), the summary rows as the result."""
    from prefect.states import Completed, Failed

    sources = collection.expand_inputs(list(inputs))
    if runner in ("local", "", None):
        rows = collection.run_collection(sources, settings, parallel=False, batch=batch)
    else:
        with collection.api_for_workers():
            rows = collection.collection_flow.with_options(task_runner=collection.make_task_runner(runner))(
                sources, settings, parallel=True, batch=batch)
    failed = [r for r in rows if r["status"] != "completed"]
    if failed:
        return Failed(message=f"{len(failed)} of {len(rows)} videos failed: "
                      + "; ".join(collection.error_text(r) for r in failed), data=rows)
    return Completed(message=f"{len(rows)} videos completed", data=rows)


def ensure_process_pool(pool: str) -> None:
    """Create the process work pool ``pool`` when it does not exist."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.actions import WorkPoolCreate
    from prefect.exceptions import ObjectNotFound

    with get_client(sync_client=True) as client:
        try:
            wp = client.read_work_pool(pool)
        except ObjectNotFound:
            client.create_work_pool(WorkPoolCreate(name=pool, type="process"))
            return
        if wp.type != "process":
            raise ValueError(f"work pool {pool!r} is of type {wp.type!r}; expected a process work pool")


def deploy(name: str, pool: str, settings: dict[str, Any], inputs: list[str] | None = None,
           runner: str = "local", batch: int = 0) -> str:
    """Register ``depthsync-collection/<name>`` on the process pool ``pool``; its id."""
    from prefect.types.entrypoint import EntrypointType

    ensure_process_pool(pool)
    params: dict[str, Any] = {"settings": settings, "runner": runner, "batch": int(batch or 0)}
    if inputs:
        params["inputs"] = _absolute(list(inputs))
    # Prefect prints a table of the deployments to stdout: send it to stderr (stdout stays JSON)
    with contextlib.redirect_stdout(sys.stderr):
        dep_id = collection_deployment.deploy(
            name=name, work_pool_name=pool, parameters=params, entrypoint_type=EntrypointType.MODULE_PATH,
            build=False, push=False, print_next_steps=False, ignore_warnings=True,
            description="depthsync collection: every input through the video flow into the store",
            tags=["depthsync"],
        )
    return str(dep_id)


def run_deployment(name: str, inputs: list[str] | None = None, timeout: float | None = None):
    """Trigger a run of ``depthsync-collection/<name>`` (``inputs`` overriding the default) and
    wait up to ``timeout`` seconds for it to end (None: until it ends, 0: do not wait); the flow run."""
    from prefect.deployments import run_deployment as _run

    params = {"inputs": _absolute(list(inputs))} if inputs else {}
    return _run(f"{FLOW_NAME}/{name}", parameters=params, timeout=timeout)
