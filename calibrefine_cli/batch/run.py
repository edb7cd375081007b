"""Calibrate many bags: each in its own work dir, on a pool of worker processes, with one matcher per site.

Schedule (`run_batch`):
1. Sites with two or more bags and no matcher of their own: every bag is extracted and detected, their
   detections are pooled (`pipeline.run_pool`) into `OUT/<site>/site.calib`, and the CFD is trained label-free
   there once (`pipeline.run_match`). A site whose pooled search refuses calibrates its bags one by one.
2. Every bag: the stages of `calib refine BAG` (`pipeline.run_pipeline`, cached) with the site's matcher, then
   optionally its report.
A bag that fails gets its error row and the others go on. Tasks are the same functions whether they run here
(`jobs=1`), on a local process pool or on a Dask cluster (`executor`), so a batch's results are the ones single
runs of the same bags and options give.
"""

from __future__ import annotations

import contextlib
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from calibrefine_cli.batch.inputs import BatchItem, work_dirs
from calibrefine_cli.config import Config, with_updates
from calibrefine_cli.errors import CalibError, InputError
from calibrefine_cli.io.workdir import WorkDir

SITE_WORK = "site.calib"  # the pooled work dir of a site, under OUT/<site>/


@dataclass(frozen=True)
class BagTask:
    """One bag's calibration as a worker runs it (picklable)."""

    item: BatchItem
    work: Path
    config: Config
    force: bool = False
    report: bool = True
    note: str = ""  # what the schedule decided for this bag (e.g. the site matcher it uses)


@dataclass
class BagResult:
    """One row of the batch summary. status: ok, error (exit_code 2, 4: bad input, refused) or internal (3)."""

    site: str
    bag: str
    work: str
    status: str
    exit_code: int
    error: str = ""
    stage: str = ""
    aed_px: float | None = None
    rmse_px: float | None = None
    pairs: int | None = None
    coverage: float | None = None
    confidence: float | None = None
    H: list[float] = field(default_factory=list)  # row-major 3x3, LiDAR ground (x, y, 1) -> pixels
    matcher: str = ""  # label-free, the site matcher's path, or the bag's own --model
    note: str = ""
    seconds: float = 0.0
    report: str = ""
    truth_aed_px: float | None = None  # simulated bags only: the result's truth-pair AED
    # the image-stamp offset measured on the moving matches (refine/clock.py), s
    clock_offset_s: float | None = None
    # the --time-offset (manifest column time_offset_s) to rerun with, where that offset is a warning
    suggested_time_offset_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _error_row(task: BagTask, error: BaseException, started: float) -> BagResult:
    if isinstance(error, CalibError):
        status, code, line = "error", error.exit_code, " ".join(str(error).split())
    else:
        frames = traceback.extract_tb(error.__traceback__)
        where = f" at {Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else ""
        status, code, line = (
            "internal",
            3,
            f"internal error {type(error).__name__}{where}: {' '.join(str(error).split())}",
        )
    return BagResult(
        task.item.site,
        str(task.item.bag),
        str(task.work),
        status,
        code,
        error=line,
        note=task.note,
        seconds=round(time.perf_counter() - started, 2),
    )


def calibrate_bag(task: BagTask) -> BagResult:
    """Run every stage `calib refine BAG` runs (cached) and, when asked, its report; never raises."""
    from calibrefine_cli.pipeline import run_pipeline

    started = time.perf_counter()
    try:
        summary = run_pipeline(task.item.bag, task.work, task.config)
        report_path = ""
        if task.report:
            from calibrefine_cli.report.build import build_report

            build_report(task.work, WorkDir(task.work).report, None, True, True)
            report_path = str(WorkDir(task.work).report_html)
    except Exception as error:  # one bag's failure is its row, never the batch's
        return _error_row(task, error, started)
    evidence = summary.get("evidence") or {}
    clock = summary.get("clock_offset") or {}
    truth = summary.get("truth") or {}
    truth_stage = truth.get(summary["stage"]) if isinstance(truth.get(summary["stage"]), dict) else None
    return BagResult(
        task.item.site,
        str(task.item.bag),
        str(task.work),
        "ok",
        0,
        stage=summary["stage"],
        aed_px=summary["aed_px"],
        rmse_px=summary["rmse_px"],
        pairs=summary["pairs"],
        coverage=summary["coverage"],
        confidence=evidence.get("confidence"),
        H=[float(value) for row in summary["H"] for value in row],
        matcher=task.config.match.model or "label-free",
        note="; ".join(filter(None, [task.note, _clock_note(clock)])),
        seconds=round(time.perf_counter() - started, 2),
        report=report_path,
        truth_aed_px=truth_stage["aed_px"] if truth_stage else None,
        clock_offset_s=clock.get("offset_s"),
        suggested_time_offset_s=clock["suggested_time_offset_s"] if clock.get("significant") else None,
    )


def _clock_note(clock: dict[str, Any]) -> str:
    """The summary row's word on a clock warning that the fit beside a lead of the boxes does not confirm."""
    if clock.get("significant") and not clock.get("confirmed", True):
        return "the clock warning is not confirmed beside a lead of the boxes: check the camera's stamps"
    return ""


@dataclass(frozen=True)
class SiteTask:
    """The pooled label-free matcher of one site, trained from its bags' detections (picklable)."""

    site: str
    bags: list[BagTask]
    work: Path
    config: Config
    force: bool = False


@dataclass
class SiteResult:
    site: str
    model: Path | None  # None: the site's bags calibrate label-free one by one
    failed: dict[str, BagResult]  # bag path -> the row of a bag that could not be extracted or detected
    note: str


def train_site_matcher(task: SiteTask) -> SiteResult:
    """Extract and detect each bag of the site in its own work dir, pool them, train the CFD label-free once."""
    from calibrefine_cli.pipeline import run_detect, run_extract, run_match, run_pool

    failed: dict[str, BagResult] = {}
    prepared = []
    for bag in task.bags:
        started = time.perf_counter()
        try:
            run_extract(bag.item.bag, bag.work, bag.config, bag.force)
            run_detect(bag.work, bag.config, False)
            prepared.append(bag.work)
        except Exception as error:
            failed[str(bag.item.bag)] = _error_row(bag, error, started)
    if len(prepared) < 2:
        return SiteResult(
            task.site, None, failed, "fewer than two bags of the site could be read: label-free per bag"
        )
    try:
        run_pool(task.work, prepared, task.force)
        run_match(task.work, task.config, task.force)
    except CalibError as error:
        line = " ".join(str(error).split())
        return SiteResult(task.site, None, failed, f"site matcher refused ({line}): label-free per bag")
    return SiteResult(task.site, WorkDir(task.work).model, failed, f"site matcher of {len(prepared)} bags")


class InlineExecutor(Executor):
    """`--jobs 1`: tasks run in this process, one at a time, when `run_next` asks (not at submit, so each
    finished bag is reported as it finishes and Ctrl-C stops the batch at once); the same tasks as a pool."""

    def __init__(self) -> None:
        self._queued: dict[Future[Any], tuple[Callable[..., Any], tuple[Any, ...], dict[str, Any]]] = {}

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        future: Future[Any] = Future()
        self._queued[future] = (fn, args, kwargs)
        return future

    def run_next(self, future: Future[Any]) -> Future[Any]:
        fn, args, kwargs = self._queued.pop(future)
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as error:  # KeyboardInterrupt and SystemExit stop the batch
            future.set_exception(error)
        return future


def _next_finished(pending: dict[Future[Any], Any], executor: Executor) -> Future[Any]:
    """The next finished task: the first queued one run here, or whichever a pool finishes first."""
    if isinstance(executor, InlineExecutor):
        return executor.run_next(next(iter(pending)))
    return next(iter(as_completed(pending)))


class WorkerPool(ProcessPoolExecutor):
    """Spawned worker processes (no forked torch or thread state) that Ctrl-C can stop at once."""

    def terminate(self) -> None:
        """Stop every worker now (their work dirs keep only finished stages: artifacts are renamed into
        place and the manifest is written last), then shut the pool down."""
        for process in list((getattr(self, "_processes", None) or {}).values()):
            process.terminate()
        self.shutdown(wait=True, cancel_futures=True)


def local_executor(jobs: int) -> Executor:
    """`jobs` worker processes, or this process for one job."""
    if jobs <= 1:
        return InlineExecutor()
    import multiprocessing

    return WorkerPool(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))


@contextlib.contextmanager
def dask_executor(address: str, jobs: int) -> Iterator[Executor]:
    """A concurrent.futures view of a Dask distributed cluster: `local` starts a LocalCluster of `jobs` worker
    processes (one thread each) on this machine, anything else is a scheduler address (tcp://host:8786).
    Needs the `cluster` extra; the bags and OUT must be on a path every worker sees."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as error:
        raise InputError(
            "--scheduler needs dask.distributed: pip install 'calibrefine[cluster]' (or use --jobs N)"
        ) from error
    cluster = None
    try:
        if address == "local":
            cluster = LocalCluster(
                n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None
            )
            client = Client(cluster)
        else:
            client = Client(address, timeout="10s")
    except (OSError, TimeoutError) as error:
        if cluster is not None:
            cluster.close()
        raise InputError(
            f"--scheduler {address}: cannot reach the Dask scheduler ({error}); check the address"
        ) from error
    try:
        yield client.get_executor(pure=False)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def bag_config(base: Config, item: BatchItem) -> Config:
    """The batch's configuration with a manifest row's own options on top."""
    sections = {name: with_updates(getattr(base, name), **values) for name, values in item.options.items()}
    return replace(base, **sections) if sections else base


def plan(
    items: list[BatchItem], out: Path, config: Config, force: bool, report: bool, site_models: bool
) -> tuple[list[BagTask], list[SiteTask]]:
    """Every bag's task, and the site matchers to train first (sites of 2+ bags with no matcher given)."""
    tasks = [
        BagTask(item, work, bag_config(config, item), force, report)
        for item, work in zip(items, work_dirs(items, out), strict=True)
    ]
    sites: dict[str, list[BagTask]] = {}
    for task in tasks:
        sites.setdefault(task.item.site, []).append(task)
    site_tasks = []
    if site_models:
        for site, members in sites.items():
            if len(members) >= 2 and all(member.config.match.model is None for member in members):
                site_work = members[0].work.parent / SITE_WORK
                site_tasks.append(SiteTask(site, members, site_work, config, force))
    return tasks, site_tasks


def run_batch(
    items: list[BatchItem],
    out: Path,
    config: Config,
    executor: Executor,
    on_result: Callable[[BagResult], None] | None = None,
    force: bool = False,
    report: bool = True,
    site_models: bool = True,
) -> list[BagResult]:
    """Calibrate `items` under `out` (see the module doc); returns one row per bag, in the items' order.
    `on_result` is called in this process as each bag finishes (progress, --jsonl, the summary files)."""
    tasks, site_tasks = plan(items, out, config, force, report, site_models)
    results: dict[str, BagResult] = {}

    def finished(result: BagResult) -> None:
        results[result.bag] = result
        if on_result:
            on_result(result)

    pending: dict[Future[Any], BagTask | SiteTask] = {}
    in_site = {str(bag.item.bag) for site in site_tasks for bag in site.bags}
    for site_task in site_tasks:
        pending[executor.submit(train_site_matcher, site_task)] = site_task
    for task in tasks:
        if str(task.item.bag) not in in_site:
            pending[executor.submit(calibrate_bag, task)] = task
    try:
        while pending:
            future = _next_finished(pending, executor)
            source = pending.pop(future)
            _handle(future, source, finished, pending, executor)
    except KeyboardInterrupt:
        for future in pending:  # queued bags never start
            future.cancel()
        if isinstance(executor, WorkerPool):  # running ones stop now
            executor.terminate()
        raise
    return [results[str(task.item.bag)] for task in tasks]


def _handle(
    future: Future[Any],
    source: BagTask | SiteTask,
    finished: Callable[[BagResult], None],
    pending: dict[Future[Any], BagTask | SiteTask],
    executor: Executor,
) -> None:
    """Record a finished bag; for a finished site matcher, record its failed bags and queue the others."""
    if isinstance(source, BagTask):
        finished(future.result())
        return
    site: SiteResult = future.result()
    for failed in site.failed.values():
        finished(failed)
    for bag in source.bags:
        if str(bag.item.bag) in site.failed:
            continue
        matched = (
            replace(
                bag, config=replace(bag.config, match=with_updates(bag.config.match, model=str(site.model)))
            )
            if site.model is not None
            else bag
        )
        matched = replace(matched, note=site.note)
        pending[executor.submit(calibrate_bag, matched)] = matched


def exit_status(results: Iterable[BagResult], gate_failed: bool) -> int:
    """2 when any bag could not be read or was refused, 3 for an internal error, else 1 for a failed gate, else 0."""
    codes = {result.exit_code for result in results}
    if 3 in codes:
        return 3
    if codes & {2, 4}:
        return 2
    return 1 if gate_failed else 0
