"""`calib batch`: many bags, each in its own work dir, on worker processes; a summary to compare and gate."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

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


def batch(
    bags: Annotated[
        list[str],
        typer.Argument(
            metavar="BAGS...",
            help="Bags, quoted globs ('logs/*.mcap') or manifest files (CSV/YAML: bag, site, time_offset_s, max_dt_s, camera_detections, lidar_detections, model).",
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out", "-o", help="Folder of the batch: OUT/<site>/<bag>.calib work dirs and the summary."
        ),
    ] = Path("batch.calib"),
    jobs: Annotated[
        int, typer.Option("--jobs", "-j", help="Worker processes on this machine (1: in this process).")
    ] = 1,
    scheduler: Annotated[
        str | None,
        typer.Option(
            help="Run the bags on a Dask distributed cluster: a scheduler address (tcp://host:8786) or `local` (a LocalCluster of --jobs workers); needs the cluster extra.",
        ),
    ] = None,
    site: Annotated[
        str | None,
        typer.Option(help="Site of the bags given outside a manifest (default: each bag's folder name)."),
    ] = None,
    site_models: Annotated[
        bool,
        typer.Option(
            "--site-models/--no-site-models",
            help="Train one label-free matcher per site of 2+ bags on their pooled detections and calibrate each bag with it.",
        ),
    ] = True,
    reports: Annotated[
        bool, typer.Option("--reports/--no-reports", help="Write each bag's HTML report.")
    ] = True,
    model: Annotated[
        Path | None, typer.Option(help="CFD checkpoint for every bag, or `default` (no label-free training).")
    ] = None,
    time_offset: Annotated[float | None, typer.Option(help="Seconds added to image stamps.")] = None,
    max_dt: Annotated[float | None, typer.Option(help="Largest stamp gap for a sweep-image pair, s.")] = None,
    device: Annotated[str | None, typer.Option(help="cpu, cuda or cuda:N for the learned stages.")] = None,
    max_aed: MaxAedOption = None,
    max_rmse: MaxRmseOption = None,
    min_confidence: MinConfidenceOption = None,
    junit: JunitOption = None,
    jsonl: Annotated[
        bool, typer.Option("--jsonl", help="Print one JSON object per finished bag to stdout.")
    ] = False,
    json_output: JsonOption = False,
    force: ForceOption = False,
    quiet: QuietOption = False,
) -> None:
    """Calibrate many bags: each as `calib refine BAG` would, in OUT/<site>/<bag>.calib, with a summary
    (summary.parquet/.csv/.json, index.html). Exit 2 when a bag could not be calibrated, 1 when one fails a gate."""
    from calibrefine_cli.batch.inputs import batch_items
    from calibrefine_cli.batch.run import BagResult, dask_executor, exit_status, local_executor, run_batch
    from calibrefine_cli.batch.summary import bag_line, batch_junit, gate_problems, write_summary
    from calibrefine_cli.cli.options import build_config, check_bounds, gate_bounds
    from calibrefine_cli.errors import InputError
    from calibrefine_cli.io.artifacts import atomic_open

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
    order = {str(item.bag): index for index, item in enumerate(items)}
    finished: dict[str, BagResult] = {}

    def on_result(row: BagResult) -> None:
        finished[row.bag] = row
        rows = sorted(finished.values(), key=lambda r: order[r.bag])
        write_summary(out, rows)
        if jsonl:
            sys.stdout.write(json.dumps(row.to_dict(), allow_nan=False, default=str) + "\n")
            sys.stdout.flush()
        if not quiet:
            console.print(bag_line(row, len(finished), len(items)), markup=False)

    pool = dask_executor(scheduler, jobs) if scheduler else local_executor(jobs)
    with progress_bars(not quiet) as progress, pool as executor:
        total = progress("batch")  # a bar of finished bags on a terminal, periodic lines in a log
        if total:
            total(0, len(items))

        def counted(row: BagResult) -> None:
            on_result(row)
            if total:
                total(len(finished), len(items))

        rows = run_batch(items, out, config, executor, counted, force, reports, site_models)
    failures = {row.bag: gate_problems(row, max_aed, max_rmse, min_confidence) for row in rows}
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
