"""`calib report --compare` over work dirs, metrics.json files and batch summaries, with a baseline gate."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from calibrefine_cli.batch.run import BagResult
from calibrefine_cli.batch.summary import write_summary
from calibrefine_cli.errors import InputError
from calibrefine_cli.report.collect import collect
from calibrefine_cli.report.compare import load_runs, regressions, with_baseline
from tests.conftest import RefinedSite, run_calib


def batch_rows(aed: float) -> list[BagResult]:
    return [
        BagResult(
            "north",
            "/logs/north/a.mcap",
            "/out/north/a.calib",
            "ok",
            0,
            stage="iterative",
            aed_px=aed,
            rmse_px=aed + 1,
            pairs=120,
            confidence=0.9,
        ),
        BagResult(
            "north",
            "/logs/north/b.mcap",
            "/out/north/b.calib",
            "error",
            2,
            error="/logs/north/b.mcap: cannot open",
        ),
    ]


@pytest.mark.parametrize("name", ["summary.json", "summary.csv", "summary.parquet"])
def test_batch_summaries_load_one_run_per_bag_in_every_format(tmp_path: Path, name: str) -> None:
    write_summary(tmp_path, batch_rows(9.5))
    runs, documents = load_runs(tmp_path / name)
    assert documents == []
    assert [(run.name, run.status, run.aed_px, run.pairs) for run in runs] == [
        ("a", "ok", 9.5, 120),
        ("b", "error", None, None),
    ]


def test_deltas_match_runs_to_their_baseline_by_bag_and_the_gate_names_regressions(tmp_path: Path) -> None:
    (tmp_path / "base").mkdir()
    write_summary(tmp_path / "base", batch_rows(9.5))
    write_summary(tmp_path, batch_rows(12.0))
    runs = with_baseline(
        load_runs(tmp_path / "summary.json")[0], load_runs(tmp_path / "base" / "summary.json")[0]
    )
    assert runs[0].delta_aed_px == pytest.approx(2.5) and runs[0].baseline_aed_px == 9.5
    assert runs[1].delta_aed_px is None
    assert regressions(runs, 3.0) == []
    assert regressions(runs, 2.0) == ["a: AED 12.00 px, +2.50 px over the baseline (> 2)"]


def test_a_file_that_is_no_result_is_one_clear_error(tmp_path: Path) -> None:
    (tmp_path / "other.json").write_text(json.dumps({"hello": 1}))
    with pytest.raises(InputError, match=r"not a calib metrics\.json"):
        load_runs(tmp_path / "other.json")
    with pytest.raises(InputError, match="no such work dir or file"):
        load_runs(tmp_path / "missing.json")


def test_compare_a_work_dir_against_a_baseline_metrics_file_with_a_regression_gate(
    refined_site: RefinedSite, tmp_path: Path
) -> None:
    metrics = collect(refined_site.work)
    baseline = tmp_path / "baseline.json"
    baseline.write_text(json.dumps({**metrics, "aed_px": metrics["aed_px"] - 5.0}))  # the run got 5 px worse
    table = tmp_path / "compare.csv"
    common = ("report", "--compare", str(refined_site.work), "--baseline", str(baseline), "--csv", str(table))
    failing = run_calib(*common, "--max-regression", "1")
    assert failing.returncode == 1, failing.stderr
    assert "+5.00 px over the baseline" in failing.stderr
    passing = run_calib(*common, "--max-regression", "10", "--json")
    assert passing.returncode == 0, passing.stderr
    # stderr is a pipe here, as in a CI log: the table keeps each row on one line (no cell wraps at 80 columns)
    row_lines = [line for line in passing.stderr.splitlines() if line.startswith("│")]
    assert len(row_lines) == 1 and " Attention " in row_lines[0] and " +5.00 " in row_lines[0], passing.stderr
    assert str(refined_site.bag) in row_lines[0]
    (row,) = json.loads(passing.stdout)["compared"]
    assert row["delta_aed_px"] == pytest.approx(5.0)
    with table.open() as stream:
        (written,) = list(csv.DictReader(stream))
    assert written["work"] == metrics["work"]  # the full path, never cut
    assert float(written["delta_aed_px"]) == pytest.approx(5.0)
    alone = run_calib("report", "--compare", str(refined_site.work), "--max-regression", "1")
    assert alone.returncode == 2 and "--baseline" in alone.stderr
