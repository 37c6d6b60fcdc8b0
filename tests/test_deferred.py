"""Tasks made on first use (``depthsync_flows.deferred``): importing the tasks, the video flow's module and the
collection's imports neither Prefect nor torch; the first use makes the real Prefect task or flow."""
import json
import subprocess
import sys

from depthsync_flows.deferred import NO_CACHE, DeferredTask, task

IMPORTS = ("import json, sys\n"
           "import depthsync_flows.cli, depthsync_flows.collection, depthsync_flows.video, depthsync_flows.tasks\n"
           "from depthsync_flows.cli.common import build_settings\n"
           "from depthsync_flows.cli import build_parser\n"
           "build_settings(build_parser().parse_args(['run', 'x']), 'depthsync.zarr')\n"
           "print(json.dumps([m for m in ('prefect', 'torch', 'cv2') if m in sys.modules]))\n")


def test_importing_the_tasks_and_building_settings_imports_no_prefect_or_torch():
    r = subprocess.run([sys.executable, "-c", IMPORTS], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout.splitlines()[-1]) == []


def test_a_deferred_task_is_its_function_then_prefects_task():
    def double(x: int) -> int:
        """Twice x."""
        return 2 * x

    t = task(name="double", cache_policy=NO_CACHE, retries=2)(double)
    assert isinstance(t, DeferredTask) and t.fn is double and t.__doc__ == "Twice x." and t._task is None
    assert t.fn(4) == 8 and t._task is None  # the plain function: nothing made
    from prefect import Task
    from prefect.cache_policies import NO_CACHE as prefect_no_cache

    assert t.name == "double" and t.retries == 2  # Prefect's own attributes: the task is made, once
    real = t.prefect_task()
    assert isinstance(real, Task) and real is t.prefect_task() and real.cache_policy is prefect_no_cache
    assert t.with_options(name="other").name == "other"


def test_the_flows_are_real_prefect_flows_with_masked_parameters():
    from prefect.flows import Flow

    from depthsync_flows import collection, video

    assert isinstance(video.video_flow, Flow) and video.video_flow.name == "video"
    assert isinstance(collection.collection_flow, Flow) and collection.collection_flow.name == "collection"
    assert getattr(Flow.serialize_parameters, "_depthsync_redacts", False)
    assert collection.process_video.retries == collection.IO_RETRIES
