"""What a batch calibrates: bags given as paths, globs or manifest files (CSV or YAML), each with its site and
per-site options, and the work directory each gets under the batch's output folder."""

from __future__ import annotations

import csv
import glob
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calibrefine_cli.errors import InputError
from calibrefine_cli.io.bag import bags_in, is_bag_folder

MANIFEST_SUFFIXES = (".csv", ".yaml", ".yml")
# per-bag options a manifest may set, with the configuration key each one sets
MANIFEST_OPTIONS = {
    "time_offset_s": ("extract", "time_offset_s"),
    "max_dt_s": ("extract", "max_dt_s"),
    "camera_detections": ("camera", "detections_file"),  # bring-your-own boxes (sets detector: import)
    "lidar_detections": ("lidar", "detections_file"),
    "model": ("match", "model"),
}


@dataclass(frozen=True)
class BatchItem:
    """One bag of a batch: its path, its site (bags of one site share a matcher) and its own options
    (configuration section -> key -> value)."""

    bag: Path
    site: str
    options: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def name(self) -> str:
        """The bag's name without its format suffix (a bag folder or a .bag/.mcap/.db3 file)."""
        return (
            self.bag.name.removesuffix(self.bag.suffix)
            if self.bag.suffix in (".bag", ".mcap", ".db3")
            else self.bag.name
        )


def _is_manifest(argument: str) -> bool:
    path = Path(argument)
    return path.suffix.lower() in MANIFEST_SUFFIXES and path.is_file()


def _site_of(bag: Path) -> str:
    """A bag's site when no manifest names one: the name of its folder."""
    return bag.resolve().parent.name or "site"


def _options_of(row: dict[str, Any], source: str, base: Path) -> dict[str, dict[str, Any]]:
    options: dict[str, dict[str, Any]] = {}
    for key, value in row.items():
        if key in ("bag", "site") or value is None or value == "":
            continue
        if key not in MANIFEST_OPTIONS:
            raise InputError(
                f"{source}: unknown column or key {key!r}; use bag, site and any of {', '.join(MANIFEST_OPTIONS)}"
            )
        section, name = MANIFEST_OPTIONS[key]
        if key in ("time_offset_s", "max_dt_s"):
            try:
                value = float(value)
            except (TypeError, ValueError) as error:
                raise InputError(f"{source}: {key} {value!r} is not a number of seconds") from error
        else:
            value = str(value) if str(value) == "default" else str((base / str(value)).resolve())
        options.setdefault(section, {})[name] = value
        if name == "detections_file":
            options[section]["detector"] = "import"
    return options


def read_manifest(path: Path) -> list[BatchItem]:
    """The bags of a CSV (header: bag, site, options) or YAML (a list of mappings, or `bags:` holding one)
    manifest; relative paths are relative to the manifest's folder."""
    import yaml

    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(
            f"{path}: cannot read the batch manifest ({error}); give a CSV or YAML file"
        ) from error
    if path.suffix.lower() == ".csv":
        rows: list[dict[str, Any]] = list(csv.DictReader(text.splitlines()))
    else:
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError as error:
            raise InputError(f"{path}: not valid YAML ({str(error).splitlines()[0]})") from error
        loaded = loaded.get("bags") if isinstance(loaded, dict) else loaded
        if not isinstance(loaded, list) or not all(isinstance(row, dict) for row in loaded):
            raise InputError(
                f"{path}: expected a list of bags (each a mapping with a `bag` key), or `bags:` holding one"
            )
        rows = loaded
    if not rows:
        raise InputError(f"{path}: the manifest lists no bags")
    items = []
    for number, row in enumerate(rows, start=2 if path.suffix.lower() == ".csv" else 1):
        source = f"{path} ({'line' if path.suffix.lower() == '.csv' else 'entry'} {number})"
        if not row.get("bag"):
            raise InputError(f"{source}: no `bag`; give each row the bag's path")
        bag = (path.parent / str(row["bag"])).resolve()
        site = str(row.get("site") or _site_of(bag))
        items.append(BatchItem(bag, site, _options_of(row, source, path.parent)))
    return items


def batch_items(arguments: list[str], site: str | None = None) -> list[BatchItem]:
    """Bags from the command line: paths, shell-style globs (quoted, expanded here) and manifest files, in
    order, each bag once. `site` names the site of bags given outside a manifest (default: their folder)."""
    items: list[BatchItem] = []
    for argument in arguments:
        if _is_manifest(argument):
            items.extend(read_manifest(Path(argument)))
            continue
        matches = sorted(glob.glob(argument)) if glob.has_magic(argument) else [argument]
        if not matches:
            raise InputError(
                f"{argument}: the pattern matches no bag; check it (quote it so the shell leaves it)"
            )
        for match in matches:
            path = Path(match).resolve()
            # a folder that is not itself a bag stands for the bags under it, each of its own folder's site
            bags = bags_in(path) if path.is_dir() and not is_bag_folder(path) else [path]
            if not bags:
                raise InputError(
                    f"{match}: folder holds no bag (.bag, .mcap or a ROS2 bag folder with metadata.yaml); give "
                    "bags, a quoted glob or a manifest"
                )
            items.extend(BatchItem(bag, site or _site_of(bag)) for bag in bags)
    seen: set[Path] = set()
    unique = []
    for item in items:
        if item.bag not in seen:
            seen.add(item.bag)
            unique.append(item)
    if not unique:
        raise InputError("no bags to calibrate: give bags, a quoted glob or a manifest (CSV/YAML)")
    return unique


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "bag"


def work_dirs(items: list[BatchItem], out: Path) -> list[Path]:
    """Each bag's work dir, `OUT/<site>/<bag name>.calib`; bags of one site with the same name get `-2`, `-3`."""
    taken: dict[Path, int] = {}
    dirs = []
    for item in items:
        base = out / _slug(item.site) / f"{_slug(item.name)}.calib"
        count = taken.get(base, 0) + 1
        taken[base] = count
        dirs.append(base if count == 1 else base.with_name(f"{_slug(item.name)}-{count}.calib"))
    return dirs
