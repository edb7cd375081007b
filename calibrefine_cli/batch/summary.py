"""A batch's result files: `summary.parquet`, `summary.csv`, `summary.json` (one row per bag) and `index.html`
(a sortable table linking each bag's report, and a plot of AED per site). Written atomically after every
finished bag, so an interrupted batch leaves a valid summary of the bags it finished."""

from __future__ import annotations

import csv
import html
import io
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from calibrefine_cli.batch.run import BagResult
from calibrefine_cli.io.artifacts import atomic_open, write_json, write_table

COLUMNS = (
    "site",
    "bag",
    "status",
    "exit_code",
    "error",
    "stage",
    "aed_px",
    "rmse_px",
    "pairs",
    "coverage",
    "confidence",
    "matcher",
    "note",
    "seconds",
    "work",
    "report",
    "truth_aed_px",
    "clock_offset_s",
    "suggested_time_offset_s",
)


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def csv_text(rows: Sequence[BagResult]) -> str:
    """The summary as CSV: COLUMNS then H00..H22 (empty for a bag without a result)."""
    stream = io.StringIO()
    writer = csv.writer(stream, lineterminator="\n")
    writer.writerow([*COLUMNS, *(f"H{i}{j}" for i in range(3) for j in range(3))])
    for row in rows:
        values = row.to_dict()
        writer.writerow([_cell(values[name]) for name in COLUMNS] + [repr(value) for value in row.H])
    return stream.getvalue()


def _aed_plot(rows: Sequence[BagResult]) -> str:
    """An inline SVG: AED of each finished bag, one column per site (matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = [row for row in rows if row.aed_px is not None]
    sites = sorted({row.site for row in done})
    figure, axes = plt.subplots(figsize=(max(4.0, 1.2 * len(sites) + 2), 3.2))
    for index, site in enumerate(sites):
        values = [row.aed_px for row in done if row.site == site and row.aed_px is not None]
        axes.scatter([index] * len(values), values, s=28, alpha=0.8)
    axes.set_xticks(range(len(sites)), sites, rotation=20, ha="right")
    axes.set_ylabel("AED, px")
    axes.set_title("AED per site (each dot one bag)")
    axes.grid(axis="y", alpha=0.3)
    figure.tight_layout()
    stream = io.StringIO()
    figure.savefig(stream, format="svg")
    plt.close(figure)
    text = stream.getvalue()
    return text[text.index("<svg") :]


SORT_SCRIPT = """
<script>
document.querySelectorAll('th').forEach((header, column) => header.addEventListener('click', () => {
  const body = header.closest('table').tBodies[0];
  const ascending = header.dataset.order !== 'asc';
  header.dataset.order = ascending ? 'asc' : 'desc';
  const key = row => row.cells[column].dataset.value ?? row.cells[column].textContent;
  const rows = [...body.rows].sort((a, b) => {
    const x = key(a), y = key(b), nx = parseFloat(x), ny = parseFloat(y);
    const order = !isNaN(nx) && !isNaN(ny) ? nx - ny : x.localeCompare(y);
    return ascending ? order : -order;
  });
  rows.forEach(row => body.appendChild(row));
}));
</script>
"""


def index_html(rows: Sequence[BagResult], out: Path) -> str:
    """The batch's index page (paths relative to `out`, so the folder can be moved or served)."""
    shown = ("site", "bag", "status", "stage", "aed_px", "rmse_px", "pairs", "confidence", "seconds", "error")
    header = "".join(f"<th>{html.escape(name)}</th>" for name in shown)
    lines = []
    for row in rows:
        values = row.to_dict()
        cells = []
        for name in shown:
            text = html.escape(_cell(values[name]))
            if name == "bag" and row.report:
                link = html.escape(os.path.relpath(row.report, out))
                text = f'<a href="{link}">{html.escape(Path(row.bag).name)}</a>'
            elif name == "bag":
                text = html.escape(Path(row.bag).name)
            sort_value = "" if values[name] is None else html.escape(str(values[name]), quote=True)
            cells.append(f'<td data-value="{sort_value}">{text}</td>')
        lines.append(f'<tr class="{html.escape(row.status)}">{"".join(cells)}</tr>')
    ok = sum(row.status == "ok" for row in rows)
    plot = _aed_plot(rows) if ok else "<p>No bag has a result yet.</p>"
    return (
        "<!doctype html><html><head><meta charset='utf-8'><title>calib batch</title><style>"
        "body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}th{cursor:pointer;background:#f4f4f4}"
        "tr.error td,tr.internal td{background:#fde8e8}</style></head><body>"
        f"<h1>calib batch: {ok} of {len(rows)} bags calibrated</h1>{plot}"
        "<p>Click a column to sort. AED and RMSE are each bag's own matched pairs (the paper's metrics).</p>"
        f"<table><thead><tr>{header}</tr></thead><tbody>{''.join(lines)}</tbody></table>"
        f"{SORT_SCRIPT}</body></html>"
    )


def write_summary(out: Path, rows: Sequence[BagResult]) -> None:
    """summary.parquet / .csv / .json and index.html under `out`, each replaced atomically."""
    columns: dict[str, Any] = {name: [getattr(row, name) for row in rows] for name in COLUMNS}
    for name in (
        "aed_px",
        "rmse_px",
        "coverage",
        "confidence",
        "truth_aed_px",
        "clock_offset_s",
        "suggested_time_offset_s",
    ):
        columns[name] = [float("nan") if value is None else float(value) for value in columns[name]]
    columns["pairs"] = [-1 if value is None else int(value) for value in columns["pairs"]]
    columns["H"] = [row.H for row in rows]
    write_table(out / "summary.parquet", columns)
    with atomic_open(out / "summary.csv", "w") as stream:
        stream.write(csv_text(rows))
    write_json(out / "summary.json", {"bags": [row.to_dict() for row in rows]})
    with atomic_open(out / "index.html", "w") as stream:
        stream.write(index_html(rows, out))


def gate_problems(
    row: BagResult, max_aed: float | None, max_rmse: float | None, min_confidence: float | None
) -> list[str]:
    """The gates a finished bag fails (empty for a bag without a result: its error is its failure)."""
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


def batch_junit(rows: Sequence[BagResult], failures: dict[str, list[str]]) -> str:
    """JUnit XML: one test case per bag (classname its site); a failure for a gate, an error for a bag
    without a result."""
    import xml.etree.ElementTree as ElementTree

    suite = ElementTree.Element("testsuite", name="calib batch", tests=str(len(rows)))
    count_failed = count_errors = 0
    for row in rows:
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


def bag_line(row: BagResult, done: int, total: int) -> str:
    """The stderr line of a finished bag: `[done/total] site bag: AED .., confidence .., seconds`."""
    if row.status == "ok":
        confidence = f"{row.confidence:.2f}" if row.confidence is not None else "-"
        text = f"AED {row.aed_px:.2f} px, confidence {confidence}"
    else:
        text = f"{row.status}: {row.error}"
    return f"[{done}/{total}] {row.site} {Path(row.bag).name}: {text}, {row.seconds:.1f} s"


class SummaryWriter:
    """The finished bags of a batch in input order; the summary files are rewritten after each (`write_summary`),
    so an interrupted batch leaves a valid summary of what finished."""

    def __init__(self, out: Path, bags: list[str]) -> None:
        self.out = out
        self.order = {bag: index for index, bag in enumerate(bags)}
        self.finished: dict[str, BagResult] = {}

    @property
    def rows(self) -> list[BagResult]:
        return sorted(self.finished.values(), key=lambda row: self.order[row.bag])

    def add(self, row: BagResult) -> int:
        """Record a finished bag and rewrite the summary; the count of finished bags."""
        self.finished[row.bag] = row
        write_summary(self.out, self.rows)
        return len(self.finished)
