"""The ``collection`` flow: many videos, failures isolated per video, a summary table at the end.

Inputs are paths of videos or sequence folders, folders of them, or glob patterns
(:func:`expand_inputs`). With the default runner the videos run one after another in this
process; with ``runner="dask"`` (a local cluster of worker processes) or ``"dask://HOST:PORT"``
(an existing cluster) they run in parallel on Dask workers, each as its own ``video`` flow run.
The store must then be on storage every worker sees (a shared path or an fsspec URL).

``batch=N`` runs N videos per ``process-batch`` task run with the tasks' plain functions (no flow
run or task runs per video: Prefect's per-run cost would dominate collections of short clips).
A video that fails with a transient I/O error is retried (:func:`is_transient`), bad input never;
each row says ``attempts`` and, under ``worker``, which process ran it and how many base models it
loaded for it (``depthsync_flows.worker_cache``).

A video whose every result is already in the store is answered from it before any of this
(:func:`answer_finished`, what ``depthsync run`` does for one finished video): its row is the
run's, with ``answered_from_store``, and it costs no flow or task run whatever ``batch`` says.
Only the videos with work left reach Prefect; a rerun of a finished collection starts none.
"""
from __future__ import annotations

import glob
import os
import threading
import time
from typing import Any, Callable

from depthsync_flows import tasks
from depthsync_flows.deferred import NO_CACHE, task
from depthsync_flows.settings import RunSettings
from depthsync_flows.video import input_kind, input_name
from depthsync_storage import DepthStore
from depthsync_storage.redact import redact_url

VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")


class CollectionInputError(ValueError):
    """An argument names nothing that exists; the message names it."""


def _is_single_input(path: str) -> bool:
    """Whether a folder is one sequence (the input reader opens it, reading its first frame's header only)
    rather than a folder of them."""
    from depthsync_tasks.inputs import open_input
    from depthsync_tasks.inputs.base import headers_only

    try:
        with headers_only():  # no frame decoded (nor OpenCV imported) to tell a sequence from a folder of them
            open_input(path, max_frames=1)
        return True
    except Exception:
        return False


def expand_inputs(args: list[str]) -> list[str]:
    """Paths of the individual inputs named by ``args`` (files, folders, globs), in order, unique.

    A folder that the input reader opens as a sequence is one input; any other folder stands for
    the video files and sub-folders it holds. Files are kept even when they are not readable
    videos (the run reports them as failed). ``CollectionInputError`` for an argument that matches
    nothing.
    """
    out: list[str] = []
    for arg in args:
        if any(c in arg for c in "*?[") and not os.path.exists(arg):
            matches = sorted(glob.glob(arg, recursive=True))
            if not matches:
                raise CollectionInputError(f"input pattern {arg!r} matches no file or folder")
            out.extend(os.path.abspath(m) for m in matches)
        elif os.path.isfile(arg):
            out.append(os.path.abspath(arg))
        elif os.path.isdir(arg):
            if _is_single_input(arg):
                out.append(os.path.abspath(arg))
                continue
            children = []
            for name in sorted(os.listdir(arg)):
                if name.startswith("."):
                    continue
                p = os.path.join(arg, name)
                if os.path.isdir(p) or name.lower().endswith(VIDEO_EXTENSIONS):
                    children.append(os.path.abspath(p))
            if not children:
                raise CollectionInputError(
                    f"input folder {arg!r} holds no frames, no videos ({', '.join(VIDEO_EXTENSIONS)}) "
                    "and no sequence folders"
                )
            out.extend(children)
        else:
            raise CollectionInputError(f"input {arg!r} does not exist; "
                                       "expected a video file, a folder or a glob pattern")
    seen: set[str] = set()
    return [p for p in out if not (p in seen or seen.add(p))]


def failure_reason(exc: BaseException) -> str:
    """One line: the message of input errors as they are, others with their type."""
    from depthsync_tasks.inputs import InputError

    msg = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, (InputError, FileNotFoundError)):
        return msg
    return f"{type(exc).__name__}: {msg}"


def _row(source: str, video_id: str, result: dict[str, Any] | None, seconds: float, error: str,
         attempts: int | None = None) -> dict[str, Any]:
    if result is not None:
        return {**result, "seconds": round(seconds, 3)}
    return {"video": video_id, "source": source, "frames": None, "windows": None, "status": "failed",
            "seconds": round(seconds, 3), "metrics": {}, "computed": [], "cached": [], "error": error,
            "attempts": attempts}


#: retries of a video after a transient failure (I/O: a dropped connection, a timeout, an
#: unreachable store), never after bad input, which fails the same way every time
IO_RETRIES = 2
IO_RETRY_DELAY_S = 2.0

#: OSErrors that name a problem with the input or the path, not a passing one
_PERMANENT_OS_ERRORS = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)


#: names of exception classes (anywhere in the MRO) of passing failures of remote storage
_TRANSIENT_NAMES = ("Connection", "Timeout", "Throttl", "SlowDown", "ServiceUnavailable", "TemporarilyUnavailable")


def is_transient(exc: BaseException | None) -> bool:
    """Whether a video that failed with ``exc`` may succeed when run again.

    Walks the cause/context chain: bad input (``InputError``) and the path errors of
    ``_PERMANENT_OS_ERRORS`` (a missing file, a permission) are permanent wherever they appear;
    the first I/O error (``OSError``, ``TimeoutError``, ``EOFError``, or a class named like a
    connection, timeout or throttling error, e.g. botocore's ``EndpointConnectionError``) makes it
    transient, also under a wrapper such as ``StoreError`` ("cannot open the store" because the
    endpoint did not answer). Anything else (a ``ValueError`` of its own, a plugin's error, Dask's
    ``KilledWorker``) is not retried."""
    from depthsync_tasks.inputs import InputError

    seen = 0
    while exc is not None and seen < 10:
        if isinstance(exc, (InputError,) + _PERMANENT_OS_ERRORS):
            return False
        if isinstance(exc, (OSError, TimeoutError, EOFError)) or any(
                n in c.__name__ for c in type(exc).__mro__ for n in _TRANSIENT_NAMES):
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


def with_io_retries(fn, what: str, retries: int | None = None):
    """``fn()`` retried after transient failures (:func:`is_transient`), ``retries`` times at most
    (default ``IO_RETRIES``), ``IO_RETRY_DELAY_S`` apart; ``(result, attempts)``. The exception
    that ends it carries ``depthsync_attempts``."""
    log = tasks.log()
    retries = IO_RETRIES if retries is None else retries
    for attempt in range(1, retries + 2):
        try:
            return fn(), attempt
        except Exception as exc:
            if attempt > retries or not is_transient(exc):
                try:
                    exc.depthsync_attempts = attempt
                except AttributeError:  # an exception type without a __dict__
                    pass
                raise
            log.warning("%s: transient failure (%s), retry %d of %d in %.0fs", what, failure_reason(exc), attempt,
                        retries, IO_RETRY_DELAY_S)
            time.sleep(IO_RETRY_DELAY_S)
    raise AssertionError("unreachable")


def _retry_on_transient(task, task_run, state) -> bool:
    """Prefect's ``retry_condition_fn``: retry only transient failures (:func:`is_transient`)."""
    exc = state.data if isinstance(state.data, BaseException) else None
    if exc is None:
        try:
            exc = state.result(raise_on_failure=False)
        except Exception as e:  # the result could not be read: treat as the failure itself
            exc = e
    return is_transient(exc if isinstance(exc, BaseException) else None)


def _video_with_worker_info(source: str, settings: dict[str, Any], video_id: str,
                            plain: bool = False) -> dict[str, Any]:
    """The ``video`` flow on one input (``plain``: its body with the tasks' plain functions, no
    flow or task runs); the row says which process ran it and how many base models it loaded for
    it (0 when the process had already loaded it for an earlier video)."""
    from depthsync_flows import worker_cache
    from depthsync_flows.video import run_video

    with worker_cache.running(video_id) as info:
        if plain:
            result = run_video(source, settings, video_id, plain=True)
        else:
            from depthsync_flows.video import video_flow

            result = video_flow(source, settings, video_id, name=video_id)
    result = dict(result)
    result["worker"] = info
    return result


@task(name="process-video", cache_policy=NO_CACHE, retries=IO_RETRIES, retry_delay_seconds=IO_RETRY_DELAY_S,
      retry_condition_fn=_retry_on_transient)
def process_video(source: str, settings: dict[str, Any], video_id: str) -> dict[str, Any]:
    """One video on a (Dask) worker: the ``video`` flow as a nested flow run.

    A Dask worker keeps its process between tasks, so the base model it loads for its first video
    serves every later one (``row["worker"]["model_loads"]``). A worker that dies mid-video makes
    the scheduler run the task again on another worker (up to Dask's
    ``distributed.scheduler.allowed-failures``, then the row says ``KilledWorker``); windows the
    dead worker finished are in the store and are not recomputed.
    """
    import torch

    from prefect.runtime import task_run

    torch.set_num_threads(max(1, int(os.environ.get("DEPTHSYNC_WORKER_THREADS", "1"))))
    return {**_video_with_worker_info(source, settings, video_id), "attempts": task_run.run_count}


def _local_video(source: str, settings: dict[str, Any], video_id: str) -> dict[str, Any]:
    """One video in this process, retried like :func:`process_video` after transient failures."""
    result, attempts = with_io_retries(lambda: _video_with_worker_info(source, settings, video_id),
                                       f"video {video_id}")
    return {**result, "attempts": attempts}


def _batch_rows(items: list[tuple[str, str]], settings: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of a batch of videos run one after another with the tasks' plain functions."""
    rows = []
    for src, vid in items:
        started = time.perf_counter()
        try:
            result, attempts = with_io_retries(
                lambda: _video_with_worker_info(src, settings, vid, plain=True), f"video {vid}")
            rows.append(_row(src, vid, {**result, "attempts": attempts}, time.perf_counter() - started, ""))
        except Exception as exc:  # isolated: the batch goes on
            rows.append(_row(src, vid, None, time.perf_counter() - started, failure_reason(exc),
                             getattr(exc, "depthsync_attempts", None)))
            tasks.log().error("video %s failed: %s", vid, rows[-1]["error"])
    return rows


@task(name="process-batch", cache_policy=NO_CACHE)
def process_batch(items: list[tuple[str, str]], settings: dict[str, Any]) -> list[dict[str, Any]]:
    """Several videos in one task run: no flow run and no task runs per video or per step, which
    is what Prefect's per-run cost demands for collections of many short clips (``batch=N``).
    Every result still goes through the store with its completion record, so a batch killed
    midway (or rerun by Dask on another worker) recomputes only what was not finished; videos
    fail and are retried one by one, as with one flow run each."""
    import torch

    torch.set_num_threads(max(1, int(os.environ.get("DEPTHSYNC_WORKER_THREADS", "1"))))
    return _batch_rows(items, settings)


def claim_ids(sources: list[str], settings: dict[str, Any]) -> list[str]:
    """The video id of every input, claimed in the store in order (two inputs of one name get
    distinct ids), with retries after transient failures; no flow run."""
    s = RunSettings.from_dict(settings)

    def claim() -> list[str]:
        store = DepthStore.open(s.store)
        ids: list[str] = []
        for src in sources:
            ids.append(store.claim_video(input_name(src), src, kind=input_kind(src), taken=ids))
        return ids

    ids, _ = with_io_retries(claim, f"store {s.store}")
    return ids


#: threads that answer finished videos from the store at once (``DEPTHSYNC_ANSWER_THREADS``)
ANSWER_THREADS = int(os.environ.get("DEPTHSYNC_ANSWER_THREADS", "") or 2)


def answer_finished(sources: list[str], ids: list[str], settings: dict[str, Any]) -> dict[int, dict[str, Any]]:
    """The rows of the inputs whose every result is already in the store, by their index in
    ``sources``: read with the tasks' plain functions in probe mode (``tasks.probe``), no flow
    run, no task run, no Prefect API. Each row is what a run of the video reports (frames,
    windows, metrics, ``computed`` empty, every task under ``cached``) with
    ``answered_from_store`` set and ``seconds`` the time it took to read. An input with anything
    missing, or that cannot be read at all, is left out: the collection runs it (and reports its
    failure) as before."""
    from concurrent.futures import ThreadPoolExecutor

    from depthsync_flows import worker_cache
    from depthsync_flows.video import run_video

    def answer(src: str, vid: str) -> dict[str, Any] | None:
        started = time.perf_counter()
        try:
            with tasks.probe():  # in this thread's own context: its own probe and read snapshot
                result = run_video(src, settings, vid, probe_only=True)
        except Exception:  # tasks.NotCached (work left), or an input the run will report on
            return None
        with worker_cache.running(vid) as info:  # this process answered it, loading no model
            pass
        return _row(src, vid, {**result, "worker": info, "attempts": 1, "answered_from_store": True},
                    time.perf_counter() - started, "")

    threads = max(1, min(ANSWER_THREADS, len(sources)))
    if threads == 1:
        found = [answer(src, vid) for src, vid in zip(sources, ids)]
    else:  # the reads wait on the store and the checksums on zlib, both outside the GIL
        with ThreadPoolExecutor(threads, thread_name_prefix="depthsync-answer") as pool:
            found = list(pool.map(answer, sources, ids))
    return {i: row for i, row in enumerate(found) if row is not None}


def resume_line(rows: list[dict[str, Any]]) -> str:
    """"answered from the store: N of M videos, S s each (no flow run); K run" ('' when none was)."""
    answered = [r for r in rows if r.get("answered_from_store")]
    if not answered:
        return ""
    each = sum(r.get("seconds") or 0.0 for r in answered) / len(answered)
    return (f"answered from the store: {len(answered)} of {len(rows)} videos, {each:.3f}s each (no flow run); "
            f"{len(rows) - len(answered)} run")


def run_collection(sources: list[str], settings: dict[str, Any], parallel: bool, batch: int = 0,
                   ids: list[str] | None = None, answer: bool = True) -> list[dict[str, Any]]:
    """The rows of every input: one ``video`` flow run each (``batch=0``), or ``batch`` videos
    per ``process-batch`` task run (on Dask workers when ``parallel``).

    ``answer``: first answer every finished video from the store (:func:`answer_finished`) and
    run only the others. ``ids``: the inputs' video ids when the caller has claimed them."""
    log = tasks.log()
    if ids is None:
        ids = claim_ids(sources, settings)
    answered = answer_finished(sources, ids, settings) if answer else {}
    todo = [i for i in range(len(sources)) if i not in answered]
    ran = _run_videos([sources[i] for i in todo], [ids[i] for i in todo], settings, parallel, batch, log)
    ran_at = dict(zip(todo, ran))
    rows = [answered[i] if i in answered else ran_at[i] for i in range(len(sources))]
    log.info("collection summary:\n%s", format_summary(rows))
    from depthsync_flows import worker_cache

    for name, n in worker_cache.loads_per_worker(rows).items():
        log.info("worker %s: %d videos, %d model loads", name, n["videos"], n["model_loads"])
    return rows


def _run_videos(sources: list[str], ids: list[str], settings: dict[str, Any], parallel: bool, batch: int,
                log) -> list[dict[str, Any]]:
    """The rows of the inputs run through the tasks, in order (see :func:`run_collection`)."""
    s = RunSettings.from_dict(settings)
    if not sources:
        return []
    log.info("collection: %d videos -> %s (%s)", len(sources), redact_url(s.store),
             "parallel on Dask" if parallel else "in turn")
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    if batch and batch > 0:
        groups = [list(zip(sources, ids))[i:i + batch] for i in range(0, len(sources), batch)]
        if parallel:
            bfutures = [(g, time.perf_counter(), process_batch.submit(g, settings)) for g in groups]
            for g, started, fut in bfutures:
                try:
                    rows.extend(fut.result())
                except Exception as exc:  # the batch's task itself failed (e.g. Dask gave up on it)
                    rows.extend(_row(src, vid, None, time.perf_counter() - started, failure_reason(exc))
                                for src, vid in g)
        else:
            for i, g in enumerate(groups):
                rows.extend(process_batch(g, settings))
                el = time.perf_counter() - t0
                log.info("collection: %d/%d done, elapsed %.1fs", len(rows), len(sources), el)
    elif parallel:
        futures = [(src, vid, time.perf_counter(), process_video.submit(src, settings, vid))
                   for src, vid in zip(sources, ids)]
        for src, vid, started, fut in futures:
            try:
                result = fut.result()
                rows.append(_row(src, vid, result, result.get("seconds", time.perf_counter() - started), ""))
            except Exception as exc:  # isolate the failure: the other videos go on
                rows.append(_row(src, vid, None, time.perf_counter() - started, failure_reason(exc)))
                log.error("video %s failed: %s", vid, rows[-1]["error"])
    else:
        for i, (src, vid) in enumerate(zip(sources, ids)):
            started = time.perf_counter()
            try:
                result = _local_video(src, settings, vid)
                rows.append(_row(src, vid, result, time.perf_counter() - started, ""))
            except Exception as exc:
                rows.append(_row(src, vid, None, time.perf_counter() - started, failure_reason(exc),
                                 getattr(exc, "depthsync_attempts", None)))
                log.error("video %s failed: %s", vid, rows[-1]["error"])
            left = len(sources) - i - 1
            el = time.perf_counter() - t0
            log.info("collection: %d/%d done, elapsed %.1fs, ETA %.1fs", i + 1, len(sources), el, el / (i + 1) * left)
    return rows


def format_summary(rows: list[dict[str, Any]]) -> str:
    """The summary table: video, frames, windows, status, seconds, AbsRel / delta1, error; then,
    when some videos were answered from the store, how many and the cost of each
    (:func:`resume_line`)."""
    header = ["video", "frames", "windows", "status", "seconds", "AbsRel", "d1", "error"]
    table = [header]
    for r in rows:
        m = r.get("metrics") or {}
        absrel = _metric(m, "abs_rel")
        d1 = _metric(m, "delta1")
        table.append([
            str(r.get("video", "")), "" if r.get("frames") is None else str(r["frames"]),
            "" if r.get("windows") is None else str(r["windows"]), str(r.get("status", "")),
            f"{r.get('seconds', 0.0):.1f}", "" if absrel is None else f"{absrel:.4f}",
            "" if d1 is None else f"{d1:.4f}",
            error_text(r),
        ])
    widths = [max(len(row[i]) for row in table) for i in range(len(header) - 1)]
    lines = []
    for row in table:
        lines.append("  ".join(c.ljust(w) for c, w in zip(row[:-1], widths)) + ("  " + row[-1] if row[-1] else ""))
    resumed = resume_line(rows)
    return "\n".join([line.rstrip() for line in lines] + ([resumed] if resumed else []))


def error_text(r: dict[str, Any]) -> str:
    """The reason of a failed row, naming the input (once)."""
    err, src = r.get("error") or "", str(r.get("source", ""))
    if not err:
        return ""
    return err if src and src in err else f"{src}: {err}"


def _metric(m: dict[str, Any], name: str) -> float | None:
    """The global-alignment value of metric ``name`` from flattened metrics (``depth.abs_rel``...)."""
    for k in (f"depth.{name}", f"depth.global.{name}", name):
        if isinstance(m.get(k), float):
            return m[k]
    for k, v in m.items():
        if k.endswith("." + name) and "window" not in k and isinstance(v, float):
            return v
    return None


def make_task_runner(runner: str):
    """A Prefect task runner for ``runner``: ``dask`` (local cluster of worker processes, one
    thread each) or ``dask://HOST:PORT`` (an existing scheduler)."""
    from prefect_dask import DaskTaskRunner

    if runner == "dask":
        n = int(os.environ.get("DEPTHSYNC_DASK_WORKERS", "2"))
        return DaskTaskRunner(cluster_kwargs={"n_workers": n, "threads_per_worker": 1, "processes": True,
                                              "dashboard_address": None})
    if runner.startswith("dask://"):
        return DaskTaskRunner(address="tcp://" + runner[len("dask://"):])
    if runner.startswith("dask+tls://"):  # certificates from Dask's configuration (distributed.comm.tls.*)
        return DaskTaskRunner(address="tls://" + runner[len("dask+tls://"):])
    raise ValueError(_RUNNER_EXPECTED.format(runner=runner))


_RUNNER_EXPECTED = "runner {runner!r}: expected 'local', 'dask', 'dask://HOST:PORT' or 'dask+tls://HOST:PORT'"


def _collection(sources: list[str], settings: dict[str, Any], parallel: bool = False,
                batch: int = 0, ids: list[str] | None = None, answer: bool = True) -> list[dict[str, Any]]:
    """Every input of the collection through the ``video`` flow; a summary row per video (``ids``,
    ``answer``: see :func:`run_collection`)."""
    return run_collection(sources, settings, parallel, batch, ids=ids, answer=answer)


_made = threading.Lock()


def __getattr__(name: str) -> Any:
    """``collection_flow``, the ``collection`` Prefect flow (the body above), made when first asked for: so
    importing this module does not import Prefect, and a collection whose every video is answered from the
    store never does (:func:`run`)."""
    if name != "collection_flow":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    with _made:
        if "collection_flow" not in globals():
            from prefect import flow

            from depthsync_flows import prefect_params

            prefect_params.install()
            globals()["collection_flow"] = flow(name="collection", validate_parameters=False)(_collection)
    return globals()["collection_flow"]


def _collection_flow():
    """The flow as this module holds it now (a test may have replaced it)."""
    return globals().get("collection_flow") or __getattr__("collection_flow")


def api_for_workers():
    """A context in which worker processes started from here report to this process's API.

    Without ``PREFECT_API_URL`` Prefect runs a temporary server inside this process's session;
    worker processes would each start their own. So start it now (Prefect's own singleton, the one
    the flow would use) and export its URL to the environment the workers inherit.
    """
    from contextlib import nullcontext

    from prefect.settings import PREFECT_API_URL, get_current_settings, temporary_settings

    url = get_current_settings().api.url
    if url:
        os.environ.setdefault("PREFECT_API_URL", str(url))
        return nullcontext()
    from prefect.server.api.server import SubprocessASGIServer

    server = SubprocessASGIServer()
    server.start()
    os.environ["PREFECT_API_URL"] = server.api_url
    return temporary_settings(updates={PREFECT_API_URL: server.api_url})


def run(sources: list[str], settings: dict[str, Any], runner: str = "local", batch: int = 0,
        refuse: Callable[[str], str | None] | None = None) -> list[dict[str, Any]]:
    """Run the collection flow with the task runner named by ``runner`` (``batch``: see
    :func:`run_collection`).

    ``refuse``: asked of every input with work left (not of a finished one, which runs nothing), before
    any flow: the reason it must not run (e.g. the command line's memory bound), which makes it a failed
    row, or None.

    ``dask://HOST:PORT``: the cluster's workers must see the store and have ``PREFECT_API_URL``
    set to the same Prefect API as this process.

    Every video whose results are all in the store is answered from it first
    (:func:`answer_finished`), before any flow or task run and whatever ``batch`` says; the flow
    runs only the videos with work left, and when none has any, Prefect is not started at all
    (no flow run, no temporary server, no Dask cluster).
    """
    if runner not in ("local", "", None, "dask") and not str(runner).startswith(("dask://", "dask+tls://")):
        raise ValueError(_RUNNER_EXPECTED.format(runner=runner))  # also when no video is left to run
    log = tasks.log()
    t0 = time.perf_counter()
    ids = claim_ids(sources, settings)
    t_claim = time.perf_counter() - t0
    answered = answer_finished(sources, ids, settings)
    todo = [i for i in range(len(sources)) if i not in answered]
    refused: dict[int, dict[str, Any]] = {}
    for i in todo if refuse is not None else ():
        why = refuse(sources[i])
        if why is not None:
            refused[i] = _row(sources[i], ids[i], None, 0.0, why)
    todo = [i for i in todo if i not in refused]
    if answered:
        each = sum(r["seconds"] for r in answered.values()) / len(answered)
        log.info("collection: %d of %d videos answered from the store (%.4fs each; ids claimed in %.2fs, the store "
                 "read in %.2fs), %d with work left", len(answered), len(sources), each, t_claim,
                 time.perf_counter() - t0 - t_claim, len(todo))
    ran: list[dict[str, Any]] = []
    if todo:
        args = ([sources[i] for i in todo], settings)
        kw = {"batch": batch, "ids": [ids[i] for i in todo], "answer": False}
        if runner in ("local", "", None):
            ran = _collection_flow()(*args, parallel=False, **kw)
        else:
            task_runner = make_task_runner(runner)
            with api_for_workers():
                ran = _collection_flow().with_options(task_runner=task_runner)(*args, parallel=True, **kw)
    done = {**answered, **refused, **dict(zip(todo, ran))}
    return [done[i] for i in range(len(sources))]
