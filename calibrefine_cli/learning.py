"""Training helpers shared by the learned stages (the CFD matcher and the attention refinement)."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

import torch
from torch import nn

from calibrefine_cli.errors import ArtifactError, ModelError

TORCH_THREADS = 2  # intra-op threads of every training and inference run, whatever the machine has

Parameters = ParamSpec("Parameters")
Returned = TypeVar("Returned")


def fixed_threads(function: Callable[Parameters, Returned]) -> Callable[Parameters, Returned]:
    """Run `function` on TORCH_THREADS intra-op threads (restored afterwards).

    torch splits float32 reductions by thread count, so a matcher trained on 1 thread differs in its last
    bits from one trained on 2, and the matches can follow (measured on the README's sample). A fixed count
    makes a result the same for the same input, options and seed on any number of cores or OMP_NUM_THREADS."""

    @functools.wraps(function)
    def wrapper(*args: Parameters.args, **kwargs: Parameters.kwargs) -> Returned:
        previous = torch.get_num_threads()
        torch.set_num_threads(TORCH_THREADS)
        try:
            return function(*args, **kwargs)
        finally:
            torch.set_num_threads(previous)

    return wrapper


def save_torch_payload(payload: dict[str, Any], path: Path) -> None:
    """torch.save `payload` to `path` atomically; a failed write (a full disk: torch reports it as
    "unexpected pos") is an ArtifactError naming the file, and nothing is left at `path`."""
    import shutil

    from calibrefine_cli.io.artifacts import atomic_path

    try:
        with atomic_path(path) as temporary:
            torch.save(payload, temporary)
    except (RuntimeError, OSError) as error:
        free = shutil.disk_usage(path.parent).free if path.parent.exists() else 0
        reason = f"{free // 2**20} MiB free on its disk" if free < 2**30 else str(error).splitlines()[0][:120]
        raise ArtifactError(
            f"{path}: cannot write the checkpoint ({reason}); free space or choose another --work"
        ) from error


def torch_device(name: str) -> torch.device:
    """The torch device for `--device NAME`; asking for CUDA without one is a ModelError (exit 2)."""
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ModelError(f"--device {name}: CUDA is not available on this machine; use --device cpu")
    return torch.device(name)


def learning_rate_scale(step: int, warmup_steps: int, total_steps: int) -> float:
    """Linear warm-up then cosine decay (paper "Training Details"), floored at 1 % of the base rate."""
    warm = min(1.0, (step + 1) / max(1, warmup_steps))
    cosine = 0.5 * (1 + math.cos(math.pi * min(1.0, step / max(1, total_steps))))
    return max(warm * cosine, 0.01)


@torch.no_grad()
def ema_update(ema: nn.Module, model: nn.Module, decay: float, step: int) -> None:
    """Exponential moving average of the weights; the decay ramps up over the first steps."""
    effective = min(decay, (1 + step) / (10 + step))
    for target, source in zip(ema.state_dict().values(), model.state_dict().values(), strict=True):
        if target.dtype.is_floating_point:
            target.mul_(effective).add_(source.detach(), alpha=1 - effective)
        else:
            target.copy_(source)
