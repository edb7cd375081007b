"""`calib report --compare`: results from work dirs, `metrics.json` files and batch summaries side by side,
with deltas against a baseline and a regression gate.

Each input becomes `ComparedRun` rows: a work dir one (its metrics are collected), a `metrics.json` one, a batch
summary (`summary.json`, `.csv` or `.parquet` of `calib batch`) one per bag. A run is matched to its baseline by
its bag's path, else by its work dir's path, else by its name (the bag's or work dir's file name).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from calibrefine_cli.errors import InputError

STAGE_KEYS = {"Attention": "attention", "Iterative": "iterative", "Coarse": "coarse"}


@dataclass
class ComparedRun:
    """One calibration result: where it came from, its final metrics and, with a baseline, the deltas."""

    name: str
    source: str
    bag: str | None
    work: str | None
    status: str
    stage: str | None
    aed_px: float | None
    rmse_px: float | None
    pairs: int | None
    confidence: float | None
    truth_aed_px: float | None
    baseline_aed_px: float | None = None
    delta_aed_px: float | None = None
    delta_rmse_px: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def identities(self) -> list[str]:
        """What identifies the run to its baseline, most specific first."""
        return [key for key in (self.bag, self.work, self.name) if key]


def _finite(value: Any) -> float | None:
    if value is None or value == "":
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def _name(bag: str | None, work: str | None) -> str:
    name = Path(bag or work or "?").name
    for suffix in (".calib", ".mcap", ".bag", ".db3"):
        name = name.removesuffix(suffix)
    return name


def from_metrics(metrics: dict[str, Any], source: str) -> ComparedRun:
    """A run from `metrics.json` content (calib report), or the collected metrics of a work dir."""
    missing = [key for key in ("stage", "aed_px", "rmse_px") if key not in metrics]
    if missing:
        raise InputError(
            f"{source}: not a calib metrics.json (no {', '.join(missing)}); give a work dir, metrics.json or batch summary"
        )
    truth = metrics.get("truth") or {}
    stage_truth = truth.get(STAGE_KEYS.get(str(metrics["stage"]), str(metrics["stage"]).lower())) or {}
    return ComparedRun(
        _name(metrics.get("bag"), metrics.get("work")),
        source,
        metrics.get("bag"),
        metrics.get("work"),
        "ok",
        str(metrics["stage"]),
        _finite(metrics["aed_px"]),
        _finite(metrics["rmse_px"]),
        metrics.get("pairs"),
        _finite(metrics.get("confidence")),
        _finite(stage_truth.get("aed_px")),
    )


def from_batch_rows(rows: list[dict[str, Any]], source: str) -> list[ComparedRun]:
    """Runs from a batch summary's rows (calib batch: summary.json / .csv / .parquet)."""
    runs = []
    for row in rows:
        if "bag" not in row or "status" not in row:
            raise InputError(f"{source}: not a calib batch summary (rows need bag and status)")
        pairs = row.get("pairs")
        runs.append(
            ComparedRun(
                _name(row["bag"], row.get("work")),
                source,
                str(row["bag"]),
                row.get("work") or None,
                str(row["status"]),
                row.get("stage") or None,
                _finite(row.get("aed_px")),
                _finite(row.get("rmse_px")),
                None if pairs in (None, "", -1, "-1") else int(pairs),
                _finite(row.get("confidence")),
                _finite(row.get("truth_aed_px")),
            )
        )
    return runs


def load_runs(target: Path) -> tuple[list[ComparedRun], list[dict[str, Any]]]:
    """The runs of one --compare argument (a work dir, a metrics.json, a batch summary or a batch's folder),
    and the full metrics documents of those that have one (work dirs and metrics.json: gates and JUnit)."""
    from calibrefine_cli.io.artifacts import read_json

    if target.is_dir():
        if (target / "summary.json").is_file() and not (target / "refine").is_dir():
            return load_runs(target / "summary.json")  # a batch's output folder
        from calibrefine_cli.report.collect import collect

        metrics = collect(target)
        return [from_metrics(metrics, str(target))], [metrics]
    if not target.is_file():
        raise InputError(
            f"{target}: no such work dir or file; give work dirs, metrics.json files or batch summaries"
        )
    suffix = target.suffix.lower()
    if suffix == ".json":
        document = read_json(target)
        if isinstance(document.get("bags"), list):
            return from_batch_rows(document["bags"], str(target)), []
        return [from_metrics(document, str(target))], [document]
    if suffix == ".csv":
        with target.open(newline="") as stream:
            return from_batch_rows(list(csv.DictReader(stream)), str(target)), []
    if suffix == ".parquet":
        import pyarrow.parquet as pq

        try:
            rows = pq.read_table(target).to_pylist()
        except Exception as error:  # pyarrow raises several unrelated types for corrupt files
            raise InputError(f"{target}: unreadable Parquet ({error}); give a calib batch summary") from error
        return from_batch_rows(rows, str(target)), []
    raise InputError(f"{target}: not a work dir, metrics.json or batch summary (.json, .csv, .parquet)")


def with_baseline(runs: list[ComparedRun], baseline: list[ComparedRun]) -> list[ComparedRun]:
    """Fill each run's baseline AED and its AED / RMSE deltas (run minus baseline, px) where one matches."""
    index: dict[str, ComparedRun] = {}
    for base in baseline:
        for key in base.identities():
            index.setdefault(key, base)
    for run in runs:
        match = next((index[key] for key in run.identities() if key in index), None)
        if match is None:
            continue
        run.baseline_aed_px = match.aed_px
        if run.aed_px is not None and match.aed_px is not None:
            run.delta_aed_px = run.aed_px - match.aed_px
        if run.rmse_px is not None and match.rmse_px is not None:
            run.delta_rmse_px = run.rmse_px - match.rmse_px
    return runs


def regressions(runs: list[ComparedRun], max_regression_px: float) -> list[str]:
    """One line per run whose AED grew by more than `max_regression_px` over its baseline, or that has a
    baseline result but none of its own."""
    lines = []
    for run in runs:
        if run.delta_aed_px is not None and run.delta_aed_px > max_regression_px:
            lines.append(
                f"{run.name}: AED {run.aed_px:.2f} px, {run.delta_aed_px:+.2f} px over the baseline (> {max_regression_px:g})"
            )
        elif run.baseline_aed_px is not None and run.aed_px is None:
            lines.append(
                f"{run.name}: no result ({run.status}) where the baseline had AED {run.baseline_aed_px:.2f} px"
            )
    return lines


COLUMNS = (
    "name",
    "status",
    "stage",
    "aed_px",
    "delta_aed_px",
    "rmse_px",
    "delta_rmse_px",
    "pairs",
    "confidence",
    "truth_aed_px",
    "baseline_aed_px",
    "bag",
    "work",
    "source",
)


def compare_csv(runs: list[ComparedRun]) -> str:
    """Every run as one CSV row (full paths, numbers unrounded)."""
    stream = io.StringIO()
    writer = csv.writer(stream, lineterminator="\n")
    writer.writerow(COLUMNS)
    for run in runs:
        values = run.to_dict()
        writer.writerow(["" if values[name] is None else values[name] for name in COLUMNS])
    return stream.getvalue()


def compare_inputs(
    targets: list[Path], baseline: Path | None
) -> tuple[list[ComparedRun], list[dict[str, Any]]]:
    """Every run of the targets, with deltas when a baseline is given, and the metrics documents of those that have one."""
    compared: list[ComparedRun] = []
    documents: list[dict[str, Any]] = []
    for target in targets:
        runs, metrics = load_runs(target)
        compared.extend(runs)
        documents.extend(metrics)
    if baseline is not None:
        with_baseline(compared, load_runs(baseline)[0])
    return compared, documents


def write_compare(
    compared: list[ComparedRun],
    runs: list[dict[str, Any]],
    csv_path: Path | None,
    out: Path | None,
    force: bool,
) -> None:
    """The --compare table as CSV at `csv_path`, and in `out`: compare.json (runs and rows), compare.md
    (each run's summary) and compare.csv; every file written atomically."""
    from calibrefine_cli.io.artifacts import atomic_open, write_json
    from calibrefine_cli.report.build import check_out_dir
    from calibrefine_cli.report.render import render_markdown

    if csv_path is not None:
        with atomic_open(csv_path, "w") as stream:
            stream.write(compare_csv(compared))
    if out is None:
        return
    check_out_dir(out, force)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "compare.json", {"runs": runs, "compared": [run.to_dict() for run in compared]})
    with atomic_open(out / "compare.md", "w") as stream:
        stream.write("\n\n".join(render_markdown(run, {}) for run in runs))
    with atomic_open(out / "compare.csv", "w") as stream:
        stream.write(compare_csv(compared))


def compare_targets(
    works: list[Path] | None, work: Path | None, baseline: Path | None, max_regression: float | None
) -> list[Path]:
    """The results `calib report --compare` reads (arguments, then --work), checked: two, or one and a
    baseline; --max-regression only with a baseline."""
    targets = list(works or []) + ([work] if work else [])
    if len(targets) < 2 and baseline is None:
        raise InputError(
            "--compare needs two results, or one and --baseline FILE: calib report --compare A B ... "
            "(work dirs, metrics.json files, batch summaries)"
        )
    if max_regression is not None and baseline is None:
        raise InputError(
            "--max-regression needs --baseline FILE (the metrics.json or batch summary to compare to)"
        )
    return targets


def compare_table(compared: list[ComparedRun]) -> Any:
    """The --compare table: every value, paths folded (never cut) when the console is narrow."""
    from rich.table import Table

    table = Table(title="calibration runs")
    columns = (
        ("name", "name"),
        ("status", "status"),
        ("stage", "stage"),
        ("AED px", "aed_px"),
        ("dAED px", "delta_aed_px"),
        ("RMSE px", "rmse_px"),
        ("dRMSE px", "delta_rmse_px"),
        ("pairs", "pairs"),
        ("confidence", "confidence"),
        ("truth AED px", "truth_aed_px"),
        ("bag or work", "path"),
    )
    for title, _ in columns:
        table.add_column(title, overflow="fold")
    for run in compared:
        values = {**run.to_dict(), "path": run.bag or run.work or run.source}
        cells = []
        for _, key in columns:
            value = values[key]
            signed = key.startswith("delta") and value is not None
            cells.append(
                "-"
                if value is None
                else f"{value:+.2f}"
                if signed
                else f"{value:.2f}"
                if isinstance(value, float)
                else str(value)
            )
        table.add_row(*cells)
    return table
