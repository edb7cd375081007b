"""`calib batch`: many bags, each in its own work dir, on worker processes; a summary to compare and gate."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated

import typer

from calibrefine_cli.cli.common import console, emit_json, progress_bars


def gate_problems(
    row: object, max_aed: float | None, max_rmse: float | None, min_confidence: float | None
) -> list[str]:
    """The gates a finished bag fails (empty for a bag without a result: its error is its failure)."""
    from calibrefine_cli.batch.run import BagResult

    assert isinstance(row, BagResult)
    if row.status != "ok":
        return []
    problems = []
    if max_aed is not None and row.aed_px is not None and row.aed_px > max_aed:
        problems.append(f"AED {row.aed_px:.2f} px > {max_aed:g}")
    if max_rmse is not None and row.rmse_px is not None and row.rmse_px > max_rmse:
        problems.append(f"RMSE {row.rmse_px:.2f} px > {max_rmse:g}")
    if min_confidence is not None and (row.confidence is None or row.confidence < min_confidence):
        problems.append(
            f"confidence {row.confidence if row.confidence is not None else float('nan'):.2f} < {min_confidence:g}"
        )
    return problems


def batch_junit(rows: list[object], failures: dict[str, list[str]]) -> str:
    """JUnit XML: one test case per bag (classname its site); a failure for a gate, an error for a bag
    without a result."""
    import xml.etree.ElementTree as ElementTree

    from calibrefine_cli.batch.run import BagResult

    suite = ElementTree.Element("testsuite", name="calib batch", tests=str(len(rows)))
    count_failed = count_errors = 0
    for row in rows:
        assert isinstance(row, BagResult)
        case = ElementTree.SubElement(
            suite, "testcase", classname=row.site, name=Path(row.bag).name, time=f"{row.seconds:.2f}"
        )
        if row.status != "ok":
            count_errors += 1
            ElementTree.SubElement(case, "error", message=row.error, type=row.status)
        elif failures.get(row.bag):
            count_failed += 1
            ElementTree.SubElement(case, "failure", message="; ".join(failures[row.bag]), type="gate")
    suite.set("failures", str(count_failed))
    suite.set("errors", str(count_errors))
    return ElementTree.tostring(suite, encoding="unicode", xml_declaration=True) + "\n"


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
    time_offset: Annotated[
        float | None, typer.Option(help="Seconds added to image stamps (default 0).")
    ] = None,
    max_dt: Annotated[float | None, typer.Option(help="Largest stamp gap for a sweep-image pair, s.")] = None,
    device: Annotated[str | None, typer.Option(help="cpu, cuda or cuda:N for the learned stages.")] = None,
    max_aed: Annotated[
        float | None, typer.Option(help="Gate: exit 1 when a bag's AED exceeds this, px.")
    ] = None,
    max_rmse: Annotated[
        float | None, typer.Option(help="Gate: exit 1 when a bag's RMSE exceeds this, px.")
    ] = None,
    min_confidence: Annotated[
        float | None, typer.Option(help="Gate: exit 1 when a bag's confidence (0..1) is lower.")
    ] = None,
    junit: Annotated[Path | None, typer.Option(help="Write a JUnit XML file, one test case per bag.")] = None,
    jsonl: Annotated[
        bool, typer.Option("--jsonl", help="Print one JSON object per finished bag to stdout.")
    ] = False,
    json_output: Annotated[
        bool, typer.Option("--json", help="Print the summary as one JSON object to stdout.")
    ] = False,
    force: Annotated[bool, typer.Option("--force", help="Rerun every stage of every bag.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No per-bag lines or progress.")] = False,
) -> None:
    """Calibrate many bags: each as `calib refine BAG` would, in OUT/<site>/<bag>.calib, with a summary
    (summary.parquet/.csv/.json, index.html). Exit 2 when a bag could not be calibrated, 1 when one fails a gate."""
    from calibrefine_cli.batch.inputs import batch_items
    from calibrefine_cli.batch.run import BagResult, dask_executor, exit_status, local_executor, run_batch
    from calibrefine_cli.batch.summary import write_summary
    from calibrefine_cli.cli.options import build_config, check_bounds
    from calibrefine_cli.errors import InputError
    from calibrefine_cli.io.artifacts import atomic_open

    check_bounds(
        ("--max-aed", max_aed, 0.0, math.inf),
        ("--max-rmse", max_rmse, 0.0, math.inf),
        ("--min-confidence", min_confidence, 0.0, 1.0),
        ("--jobs", jobs, 1, 256),
    )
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
            if row.status == "ok":
                confidence = f"{row.confidence:.2f}" if row.confidence is not None else "-"
                text = f"AED {row.aed_px:.2f} px, confidence {confidence}"
            else:
                text = f"{row.status}: {row.error}"
            console.print(
                f"[{len(finished)}/{len(items)}] {row.site} {Path(row.bag).name}: {text}, {row.seconds:.1f} s",
                markup=False,
            )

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
            stream.write(batch_junit(list(rows), failures))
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
