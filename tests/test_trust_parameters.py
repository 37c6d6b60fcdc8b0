"""Issue 40, finding 12 (the Prefect part): the parameters Prefect records for a flow run hold no credential.

A store URL with credentials in it and a plugin option named like a secret reach the flow as given (the run
uses them); the copy Prefect sends to its API, and keeps in its database and shows in its UI, has them
masked. The deployment's flow keeps its parameters: its worker runs with what the API holds."""
from __future__ import annotations

import uuid

SECRET = "wJalrXUtnFEMI-K7MDENG"


def _settings_with_secrets(store: str, option: bool = True) -> dict:
    """The small run's settings on ``store``; with ``option``, a model option named like a secret (the
    model is not built from these)."""
    from conftest import small_settings

    s = small_settings("/unused", preset="baseline")
    s.store = store
    if option:
        s.model = {**s.model, "options": {**(s.model.get("options") or {}), "api_token": SECRET}}
    return s.to_dict()


def test_the_serialised_parameters_mask_credentials_for_every_depthsync_flow():
    from depthsync_flows import deploy
    from depthsync_flows.benchmark import benchmark_flow
    from depthsync_flows.collection import collection_flow
    from depthsync_flows.video import video_flow

    params = {"source": "/data/clip.mp4", "settings": _settings_with_secrets(f"s3://AKIAKEY:{SECRET}@b/s.zarr")}
    for f in (video_flow, collection_flow, collection_flow.with_options(retries=1), benchmark_flow):
        out = f.serialize_parameters(params)
        assert SECRET not in repr(out), (f.name, out)
        assert out["settings"]["store"] == "s3://***@b/s.zarr" and out["source"] == "/data/clip.mp4"
    assert params["settings"]["store"].endswith(f"{SECRET}@b/s.zarr")  # the run's own values are untouched
    # the deployment's flow runs on a worker from the parameters the API holds: they stay as given
    assert SECRET in repr(deploy.collection_deployment.serialize_parameters(params))


def test_a_flow_run_on_a_store_with_credentials_records_none(prefect_harness, scene_folder):
    """The whole path: a ``video`` flow run on a store whose URL carries a secret (``memory://`` takes the
    user info as part of its path, so the run works), then its parameters as the API returns them."""
    from depthsync_flows.video import video_flow
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterName

    name = f"secret-{uuid.uuid4().hex[:8]}"
    store = f"memory://user:{SECRET}@host/{name}.zarr"
    result = video_flow(str(scene_folder), _settings_with_secrets(store, option=False), name=name)
    assert result["stitched"], result
    with get_client(sync_client=True) as client:
        runs = client.read_flow_runs(flow_run_filter=FlowRunFilter(name=FlowRunFilterName(any_=[f"video-{name}"])))
    assert len(runs) == 1, runs
    recorded = runs[0].parameters
    assert SECRET not in repr(recorded), recorded
    assert recorded["settings"]["store"] == f"memory://***@host/{name}.zarr"
