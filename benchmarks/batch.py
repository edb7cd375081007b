"""`calib batch` wall time against single runs, and what a site-shared matcher saves.

Usage: python benchmarks/batch.py [--bags-per-site 4] [--frames 60] [--bags DIR]

Two sites (the default camera pose, and another: 9 m high, heading 30 deg, tilted 24 deg down), bags of
640 x 360 / 16 channels with other traffic each (seeds 31.. per site). Prints, measured in one run:
1. the sum of single label-free `calib refine BAG` runs, one after the other;
2. `calib batch --no-site-models` with --jobs 1, --jobs 2 and --scheduler local --jobs 2 (the same work as 1.);
3. `calib batch` with one pooled matcher per site (--jobs 1): the site's training, then each bag's seconds
   against its label-free single run;
4. whether every batch row's H equals its single run's (2.) and the truth-pair AED of both schedules.
Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common import OTHER_POSE, SMALL

from calibrefine_cli.sim.simulate import SimConfig, simulate


def calib(*args: str) -> tuple[float, subprocess.CompletedProcess[str]]:
    started = time.perf_counter()
    result = subprocess.run(
        [sys.executable, "-m", "calibrefine_cli.cli.app", *args], capture_output=True, text=True
    )
    return time.perf_counter() - started, result


def make_bags(folder: Path, per_site: int, frames: int) -> list[Path]:
    bags = []
    for site, pose in (("north", {}), ("east", OTHER_POSE)):
        for index in range(per_site):
            bag = folder / site / f"bag{index}"
            if not (bag / "metadata.yaml").exists():
                simulate(SimConfig(seed=31 + index, frames=frames, **SMALL, **pose), bag, force=True)
            bags.append(bag)
    return bags


def rows_of(result: subprocess.CompletedProcess[str]) -> dict[str, dict[str, Any]]:
    if result.returncode not in (0, 2):
        raise SystemExit(f"calib batch failed ({result.returncode}):\n{result.stderr[-2000:]}")
    return {row["bag"]: row for row in json.loads(result.stdout)["bags"]}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--bags-per-site", type=int, default=4)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--bags", type=Path, default=None, help="Folder to cache the simulated bags in.")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as temporary:
        scratch = Path(temporary)
        bags = make_bags(args.bags or scratch / "bags", args.bags_per_site, args.frames)
        single: dict[str, tuple[float, dict[str, Any] | None]] = {}
        for index, bag in enumerate(bags):
            seconds, result = calib(
                "refine", str(bag), "--work", str(scratch / f"single{index}"), "--json", "-q"
            )
            single[str(bag.resolve())] = (
                seconds,
                json.loads(result.stdout) if result.returncode == 0 else None,
            )
        total = sum(seconds for seconds, _ in single.values())
        refused = sum(summary is None for _, summary in single.values())
        print(f"{len(bags)} bags ({args.frames} frames, 640 x 360) over 2 sites; {refused} refused alone")
        print(f"  single label-free runs one after the other: {total:.1f} s")
        walls = {}
        for name, options in (
            ("--jobs 1", ["--jobs", "1"]),
            ("--jobs 2", ["--jobs", "2"]),
            ("--scheduler local --jobs 2", ["--scheduler", "local", "--jobs", "2"]),
        ):
            out = scratch / f"batch_{len(walls)}"
            seconds, result = calib(
                "batch",
                *map(str, bags),
                "--out",
                str(out),
                "--no-site-models",
                "--no-reports",
                "--json",
                "-q",
                *options,
            )
            rows = rows_of(result)
            same = all(
                (summary is None and rows[bag]["status"] != "ok")
                or (summary is not None and [v for line in summary["H"] for v in line] == rows[bag]["H"])
                for bag, (_, summary) in single.items()
            )
            walls[name] = seconds
            print(
                f"  calib batch --no-site-models {name}: {seconds:.1f} s, {total / seconds:.2f}x the single runs; "
                f"every H identical to its single run: {same}"
            )
        seconds, result = calib(
            "batch", *map(str, bags), "--out", str(scratch / "sites"), "--no-reports", "--json", "-q"
        )
        rows = rows_of(result)
        print(
            f"  calib batch (one pooled matcher per site, --jobs 1): {seconds:.1f} s, {total / seconds:.2f}x the single runs"
        )
        for site in ("north", "east"):
            manifest = scratch / "sites" / site / "site.calib" / "match" / "manifest.json"
            if manifest.is_file():
                print(
                    f"    {site}: pooled label-free matcher trained in {json.loads(manifest.read_text())['seconds']:.1f} s"
                )
        for bag, row in rows.items():
            alone_s, alone = single[bag]
            alone_aed = alone["truth"][alone["stage"]]["aed_px"] if alone and alone.get("truth") else None
            print(
                f"    {row['site']}/{Path(bag).name}: {row['status']}, {row['seconds']:.1f} s with the site matcher "
                f"against {alone_s:.1f} s label-free ({alone_s / max(row['seconds'], 1e-9):.1f}x); truth-pair AED "
                f"{row['truth_aed_px'] if row['truth_aed_px'] is None else round(row['truth_aed_px'], 2)} px "
                f"against {alone_aed if alone_aed is None else round(alone_aed, 2)} px label-free"
            )


if __name__ == "__main__":
    main()
