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
    for name in ("aed_px", "rmse_px", "coverage", "confidence", "truth_aed_px"):
        columns[name] = [float("nan") if value is None else float(value) for value in columns[name]]
    columns["pairs"] = [-1 if value is None else int(value) for value in columns["pairs"]]
    columns["H"] = [row.H for row in rows]
    write_table(out / "summary.parquet", columns)
    with atomic_open(out / "summary.csv", "w") as stream:
        stream.write(csv_text(rows))
    write_json(out / "summary.json", {"bags": [row.to_dict() for row in rows]})
    with atomic_open(out / "index.html", "w") as stream:
        stream.write(index_html(rows, out))
