"""Several captures of one site pooled into one work directory, as one extract + detect."""

from __future__ import annotations

from pathlib import Path

from calibrefine_cli.errors import InputError
from calibrefine_cli.io.artifacts import begin_stage, holds_work_lock, stage_is_current, stage_run_id
from calibrefine_cli.io.workdir import WorkDir
from calibrefine_cli.pipeline.stage import StageResult, finished


@holds_work_lock
def run_pool(work: Path, captures: list[Path], force: bool = False) -> list[StageResult]:
    """Pool the detections of several captures of one site (finished work dirs) into `work`, as one
    extract + detect: frames renumbered one capture after another, each frame remembering its capture
    (`capture` column; the blobs stay in the captures' extract dirs, `extract/captures.json`). The match,
    coarse and refine stages then fit one H to all of them."""
    import numpy as np

    from calibrefine_cli.io.arrays import NpyRows, NpyRowWriter
    from calibrefine_cli.io.artifacts import read_json, read_table, write_json, write_table
    from calibrefine_cli.io.extract import CAPTURES_FILE

    sources = [capture.resolve() for capture in captures]
    if work.resolve() in sources:
        raise InputError(
            f"{work}: the joint work directory must not be one of the captures; choose another --work"
        )
    inputs = {}
    for index, source in enumerate(sources):
        inputs[f"capture{index}_extract"] = stage_run_id(WorkDir(source).extract)
        inputs[f"capture{index}_detect"] = stage_run_id(WorkDir(source).detect)
    params = {"captures": [str(source) for source in sources]}
    extract_dir, detect_dir = WorkDir(work).extract, WorkDir(work).detect
    if (
        not force
        and stage_is_current(extract_dir, params, inputs)
        and stage_is_current(detect_dir, params, inputs)
    ):
        return [finished(extract_dir, "extract", True), finished(detect_dir, "detect", True)]
    frames = [read_table(WorkDir(source).frames) for source in sources]
    sizes = {(int(f["image_width"][0]), int(f["image_height"][0])) for f in frames if len(f["frame"])}
    if len(sizes) > 1:
        raise InputError(
            f"the captures have different image sizes ({', '.join(f'{w}x{h}' for w, h in sorted(sizes))}); "
            "a joint calibration needs one camera at one resolution"
        )
    offsets = np.concatenate([[0], np.cumsum([len(f["frame"]) for f in frames])]).astype(np.int64)
    extract_run = begin_stage(extract_dir, "extract", params, inputs)
    pooled = {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}
    pooled["frame"] = np.arange(offsets[-1], dtype=np.int64)
    pooled["capture"] = np.repeat(np.arange(len(frames)), np.diff(offsets)).astype(np.int64)
    write_table(extract_dir / "frames.parquet", pooled)
    write_json(extract_dir / CAPTURES_FILE, {"extract_dirs": [str(WorkDir(s).extract) for s in sources]})
    extract_run.finish(
        ["frames.parquet", CAPTURES_FILE], {"frames": int(offsets[-1]), "captures": len(sources)}
    )
    detect_run = begin_stage(detect_dir, "detect", params, inputs)
    for name in ("camera.parquet", "lidar.parquet"):
        tables = [read_table(source / "detect" / name) for source in sources]
        table = {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}
        table["frame"] = np.concatenate(
            [t["frame"] + offset for t, offset in zip(tables, offsets, strict=False)]
        )
        write_table(detect_dir / name, table)
    for name in ("crops.npy", "points.npy"):
        parts = [NpyRows(source / "detect" / name) for source in sources]
        with NpyRowWriter(detect_dir / name, parts[0].shape[1:], parts[0].dtype) as pooled_rows:
            for part in parts:
                for start in range(0, len(part), 4096):  # a few rows at a time: long captures stay on disk
                    pooled_rows.append(part[start : start + 4096])
            pooled_rows.commit()
    grounds = [read_json(WorkDir(source).ground) for source in sources]
    ground = {k: float(np.mean([g[k] for g in grounds])) for k in ("a", "b", "c")}
    write_json(detect_dir / "ground.json", {"equation": grounds[0]["equation"], **ground})
    detect_run.finish(
        ["camera.parquet", "lidar.parquet", "crops.npy", "points.npy", "ground.json"],
        {"frames": int(offsets[-1]), "captures": len(sources)},
    )
    return [finished(extract_dir, "extract", False), finished(detect_dir, "detect", False)]
