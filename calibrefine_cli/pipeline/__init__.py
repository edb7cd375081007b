"""Stage orchestration over a work directory: the cached-stage skeleton (`stage.py`), the stage runners
(`stages.py`, `pool.py`) and `run_pipeline` (`run.py`). Runners read artifacts, call the algorithms, write
artifacts; the algorithms never see a work directory. See docs/architecture.md."""

from calibrefine_cli.io.workdir import bag_path_of, default_work_dir
from calibrefine_cli.pipeline.pool import run_pool
from calibrefine_cli.pipeline.preload import LATER_STAGE_MODULES, preload_in_background
from calibrefine_cli.pipeline.run import refine_targets, run_pipeline
from calibrefine_cli.pipeline.stage import ProgressFactory, StageResult, upstream
from calibrefine_cli.pipeline.stages import (
    run_attention,
    run_coarse,
    run_detect,
    run_extract,
    run_match,
    run_refine,
)

__all__ = [
    "LATER_STAGE_MODULES",
    "ProgressFactory",
    "StageResult",
    "bag_path_of",
    "default_work_dir",
    "preload_in_background",
    "refine_targets",
    "run_attention",
    "run_coarse",
    "run_detect",
    "run_extract",
    "run_match",
    "run_pipeline",
    "run_pool",
    "run_refine",
    "upstream",
]
