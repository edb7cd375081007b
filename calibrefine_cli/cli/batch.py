"""`calib batch`: many bags, each in its own work dir, on worker processes; a summary to compare and gate."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from calibrefine_cli.cli.common import (
    ForceOption,
    JsonOption,
    JunitOption,
    MaxAedOption,
    MaxRmseOption,
    MinConfidenceOption,
    QuietOption,
    console,
    emit_json,
    progress_bars,
)

# the options of `calib batch`
BatchBagsOption = Annotated[
    list[str],
    typer.Argument(
        metavar="BAGS...",
        help="Bags, folders of bags (every bag under them), quoted globs ('logs/*.mcap') or manifest files (CSV/YAML: bag, site, time_offset_s, max_dt_s, camera_detections, lidar_detections, model).",
    ),
]
BatchOutOption = Annotated[
    Path,
    typer.Option(
        "--out", "-o", help="Folder of the batch: OUT/<site>/<bag>.calib work dirs and the summary."
    ),
]
BatchJobsOption = Annotated[
    int, typer.Option("--jobs", "-j", help="Worker processes on this machine (1: in this process).")
]
BatchSchedulerOption = Annotated[
    str | None,
    typer.Option(
        help="Run the bags on a Dask distributed cluster: a scheduler address (tcp://host:8786) or `local` (a LocalCluster of --jobs workers); needs the cluster extra.",
    ),
]
BatchSiteOption = Annotated[
    str | None,
    typer.Option(help="Site of the bags given outside a manifest (default: each bag's folder name)."),
]
BatchSiteModelsOption = Annotated[
    bool,
    typer.Option(
        "--site-models/--no-site-models",
        help="Train one label-free matcher per site of 2+ bags on their pooled detections and calibrate each bag with it.",
    ),
]
BatchReportsOption = Annotated[
    bool, typer.Option("--reports/--no-reports", help="Write each bag's HTML report.")
]
BatchModelOption = Annotated[
    Path | None, typer.Option(help="CFD checkpoint for every bag, or `default` (no label-free training).")
]
BatchJsonlOption = Annotated[
    bool, typer.Option("--jsonl", help="Print one JSON object per finished bag to stdout.")
]


def batch(
    bags: BatchBagsOption,
    out: BatchOutOption = Path("batch.calib"),
    jobs: BatchJobsOption = 1,
    scheduler: BatchSchedulerOption = None,
    site: BatchSiteOption = None,
    site_models: BatchSiteModelsOption = True,
    reports: BatchReportsOption = True,
    model: BatchModelOption = None,
    time_offset: Annotated[float | None, typer.Option(help="Seconds added to image stamps.")] = None,
    max_dt: Annotated[float | None, typer.Option(help="Largest stamp gap for a sweep-image pair, s.")] = None,
    device: Annotated[str | None, typer.Option(help="cpu, cuda or cuda:N for the learned stages.")] = None,
    max_aed: MaxAedOption = None,
    max_rmse: MaxRmseOption = None,
    min_confidence: MinConfidenceOption = None,
    junit: JunitOption = None,
    jsonl: BatchJsonlOption = False,
    json_output: JsonOption = False,
    force: ForceOption = False,
    quiet: QuietOption = False,
) -> None:
    """Calibrate many bags: each as `calib refine BAG` would, in OUT/<site>/<bag>.calib, with a summary
    (summary.parquet/.csv/.json, index.html). Exit 2 when a bag could not be calibrated, 1 when one fails a gate."""
    from calibrefine_cli.batch.inputs import batch_items
    from calibrefine_cli.batch.run import BagResult, dask_executor, local_executor, run_batch
    from calibrefine_cli.batch.summary import SummaryWriter, bag_line
    from calibrefine_cli.cli.options import build_config, check_bounds, gate_bounds
    from calibrefine_cli.errors import InputError

    check_bounds(*gate_bounds(max_aed, max_rmse, min_confidence), ("--jobs", jobs, 1, 256))
    items = batch_items(bags, site)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; choose another --out")
    config = build_config(
        None,
        extract={"time_offset_s": time_offset, "max_dt_s": max_dt},
        match={"model": str(model) if model else None, "device": device},
        attention={"device": device},
    )
    out.mkdir(parents=True, exist_ok=True)
    summary = SummaryWriter(out, [str(item.bag) for item in items])

    def on_result(row: BagResult) -> None:
        done = summary.add(row)
        if jsonl:
            sys.stdout.write(json.dumps(row.to_dict(), allow_nan=False, default=str) + "\n")
            sys.stdout.flush()
        if not quiet:
            console.print(bag_line(row, done, len(items)), markup=False)

    pool = dask_executor(scheduler, jobs) if scheduler else local_executor(jobs)
    with progress_bars(not quiet) as progress, pool as executor:
        total = progress("batch")  # a bar of finished bags on a terminal, periodic lines in a log
        if total:
            total(0, len(items))

        def counted(row: BagResult) -> None:
            on_result(row)
            if total:
                total(len(summary.rows), len(items))

        rows = run_batch(items, out, config, executor, counted, force, reports, site_models)
    _finish(rows, out, (max_aed, max_rmse, min_confidence), junit, json_output, quiet)


def _finish(
    rows: list[Any],
    out: Path,
    gates: tuple[float | None, float | None, float | None],
    junit: Path | None,
    json_output: bool,
    quiet: bool,
) -> None:
    """The batch's JUnit file, --json object and closing lines; exit 2 when a bag has no result, 1 when one
    fails a gate."""
    from calibrefine_cli.batch.run import exit_status
    from calibrefine_cli.batch.summary import batch_junit, gate_problems
    from calibrefine_cli.io.artifacts import atomic_open

    failures = {row.bag: gate_problems(row, *gates) for row in rows}
    if junit is not None:
        with atomic_open(junit, "w") as stream:
            stream.write(batch_junit(rows, failures))
    if json_output:
        emit_json({"out": str(out.resolve()), "bags": [row.to_dict() for row in rows]})
    ok = sum(row.status == "ok" for row in rows)
    gate_failed = [
        f"{Path(bag).name}: {'; '.join(problems)}" for bag, problems in failures.items() if problems
    ]
    if not quiet:
        console.print(
            f"batch: {ok} of {len(rows)} bags calibrated; summary {out / 'summary.csv'}, {out / 'index.html'}"
        )
    for line in gate_failed:
        console.print(f"[red]gate failed:[/red] {line}", soft_wrap=True)
    status = exit_status(rows, bool(gate_failed))
    if status:
        raise typer.Exit(status)
