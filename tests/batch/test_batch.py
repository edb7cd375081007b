"""`calib batch`: three short captures of one site and a corrupt bag, on two worker processes."""

from __future__ import annotations

import csv
import json
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from calibrefine_cli.sim.simulate import SimConfig, simulate
from tests.conftest import SMALL, run_calib, strict_json


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    folder = tmp_path_factory.mktemp("fleet")
    bags = []
    for seed in (5, 6, 7):  # one site (sensor poses fixed), other traffic; 24 frames each
        bags.append(folder / "north" / f"capture{seed}")
        simulate(SimConfig(seed=seed, **SMALL), bags[-1])
    broken = folder / "south" / "broken.mcap"
    broken.parent.mkdir()
    broken.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 8)  # a truncated, corrupt MCAP
    return [*bags, broken]


def test_a_batch_calibrates_each_bag_keeps_going_past_a_corrupt_one_and_resumes(
    fleet: list[Path], tmp_path: Path
) -> None:
    out = tmp_path / "batch"
    junit = tmp_path / "junit.xml"
    first = run_calib(
        "batch", *map(str, fleet), "--out", str(out), "--jobs", "2", "--jsonl", "--junit", str(junit)
    )
    assert first.returncode == 2, first.stderr  # a bag could not be read
    lines = [strict_json(line) for line in first.stdout.splitlines()]
    assert len(lines) == 4 and all("Traceback" not in line["error"] for line in lines)
    progress = first.stderr.splitlines()
    assert sum(line.startswith("[") and "/4] " in line for line in progress) == 4  # one line per finished bag
    assert any(line.startswith("batch: 4/4, ") for line in progress)  # the total, as a log shows it
    rows = {Path(row["bag"]).name: row for row in strict_json((out / "summary.json").read_text())["bags"]}
    broken = rows["broken.mcap"]
    assert broken["status"] == "error" and broken["exit_code"] == 2 and str(fleet[3]) in broken["error"]
    for name in ("capture6", "capture7"):  # calibrated with the site's pooled matcher
        row = rows[name]
        assert row["status"] == "ok" and row["matcher"].endswith("north/site.calib/match/model.pt"), row
        assert row["truth_aed_px"] < 8.0, row  # measured 3.66 and 4.08 px (640 x 360 images)
        assert row["suggested_time_offset_s"] is None, row  # the simulated clocks agree: no clock warning
        assert Path(row["report"]).is_file()
    assert all(row["status"] in ("ok", "error") for row in rows.values())
    with (out / "summary.csv").open() as stream:
        table = list(csv.DictReader(stream))
    assert [Path(row["bag"]).name for row in table] == [bag.name for bag in fleet]  # the order given
    assert pq.read_table(out / "summary.parquet").num_rows == 4
    index = (out / "index.html").read_text()
    assert "north/capture7.calib/report/report.html" in index and "<svg" in index
    cases = ElementTree.parse(junit).getroot().findall("testcase")
    assert len(cases) == 4 and sum(case.find("error") is not None for case in cases) == sum(
        row["status"] != "ok" for row in rows.values()
    )

    # a rerun skips what is done (every stage of every bag up to date) and gives the same rows
    refine_manifest = out / "north" / "capture7.calib" / "refine" / "manifest.json"
    run_id = json.loads(refine_manifest.read_text())["run_id"]
    again = run_calib("batch", *map(str, fleet), "--out", str(out), "--jobs", "1", "--json", "-q")
    assert again.returncode == 2
    again_rows = {Path(row["bag"]).name: row for row in strict_json(again.stdout)["bags"]}
    assert json.loads(refine_manifest.read_text())["run_id"] == run_id
    for name, row in rows.items():
        assert again_rows[name]["H"] == row["H"] and again_rows[name]["status"] == row["status"]

    # the batch's result is the one a single run of the same bag and matcher gives
    single = run_calib(
        "refine",
        str(fleet[2]),
        "--work",
        str(tmp_path / "single"),
        "--model",
        rows["capture7"]["matcher"],
        "--json",
        "-q",
    )
    assert single.returncode == 0, single.stderr
    assert [value for line in strict_json(single.stdout)["H"] for value in line] == rows["capture7"]["H"]


def test_one_process_and_a_dask_local_cluster_give_identical_rows_and_gates_exit_1(
    fleet: list[Path], tmp_path: Path
) -> None:
    pytest.importorskip("distributed")
    common = ("--json", "-q", "--no-reports")
    inline = run_calib(
        "batch", *map(str, fleet[:3]), "--out", str(tmp_path / "inline"), "--jobs", "1", *common
    )
    dask = run_calib(
        "batch",
        *map(str, fleet[:3]),
        "--out",
        str(tmp_path / "dask"),
        "--scheduler",
        "local",
        "--jobs",
        "2",
        *common,
    )
    assert inline.returncode == dask.returncode, dask.stderr
    inline_rows, dask_rows = (strict_json(result.stdout)["bags"] for result in (inline, dask))
    for a, b in zip(inline_rows, dask_rows, strict=True):
        assert (a["bag"], a["status"], a["error"], a["H"]) == (b["bag"], b["status"], b["error"], b["H"])
    model = next(row["matcher"] for row in inline_rows if row["status"] == "ok")
    gated = run_calib(
        "batch", str(fleet[2]), "--out", str(tmp_path / "gated"), "--model", model, "--max-aed", "0.01"
    )
    assert gated.returncode == 1, gated.stderr
    assert "gate failed: capture7: AED" in gated.stderr and "> 0.01" in gated.stderr


def test_an_unreachable_scheduler_is_one_clear_line(fleet: list[Path], tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    result = run_calib(
        "batch", str(fleet[2]), "--out", str(tmp_path / "o"), "--scheduler", "tcp://127.0.0.1:9"
    )
    assert result.returncode == 2 and "cannot reach the Dask scheduler" in result.stderr
    assert "Traceback" not in result.stderr


def test_batch_without_bags_or_with_a_bad_option_is_a_usage_error(tmp_path: Path) -> None:
    missing = run_calib("batch", str(tmp_path / "none" / "*.mcap"), "--out", str(tmp_path / "o"))
    assert missing.returncode == 2 and "matches no bag" in missing.stderr
    jobs = run_calib("batch", str(tmp_path), "--jobs", "0")
    assert jobs.returncode == 2 and "--jobs 0" in jobs.stderr
