"""Training and inference of the Common Feature Discriminator.

Loss: binary cross-entropy on same/differ (positives re-weighted), a contrastive term on the
normalized embeddings (pull positives together, push negatives beyond a margin) and class
cross-entropy where class labels are known. Adam (beta1 0.937, weight decay), cosine schedule with
linear warm-up, and an exponential moving average of the weights that is what gets saved and used.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from calibrefine_cli.config import MatchConfig, narrowed
from calibrefine_cli.errors import ModelError
from calibrefine_cli.geometry.sampling import greedy_match
from calibrefine_cli.io.arrays import Rows
from calibrefine_cli.io.detections import DetectionSet
from calibrefine_cli.learning import (
    ema_update,
    fixed_threads,
    learning_rate_scale,
    save_torch_payload,
    torch_device,
)
from calibrefine_cli.match.checkpoint_paths import resolve_model
from calibrefine_cli.match.model import CFDConfig, CommonFeatureDiscriminator, folded_for_inference
from calibrefine_cli.match.smoothing import logit

Progress = Callable[[int, int], None]


@dataclass
class TrainingData:
    detections: DetectionSet
    crops: Rows  # (Nc, S, S, 3) uint8 BGR (an array, or rows read from a file)
    points: Rows  # (Nl, P, 4) float32
    positives: set[tuple[int, int]]  # (camera row, lidar row)
    camera_class: np.ndarray  # (Nc,) class index or -1
    lidar_class: np.ndarray  # (Nl,) class index or -1
    lidar_candidates: list[np.ndarray] = field(default_factory=list)  # per frame lidar rows considered
    ignored: set[tuple[int, int]] = field(
        default_factory=set
    )  # pairs left out of the loss (uncertain labels)


_MATCH_DEFAULTS = MatchConfig()
UNCAPPED_STEPS = 2**62  # max_steps of a training run that trains every epoch it is given


@dataclass(frozen=True)
class TrainSettings:
    """How the CFD trains; the defaults are `MatchConfig`'s (`settings_of` takes a configuration's values)."""

    epochs: int = _MATCH_DEFAULTS.epochs
    max_steps: int = _MATCH_DEFAULTS.max_steps
    batch_frames: int = _MATCH_DEFAULTS.batch_frames
    batch_crops: int = _MATCH_DEFAULTS.batch_crops
    learning_rate: float = _MATCH_DEFAULTS.learning_rate
    weight_decay: float = _MATCH_DEFAULTS.weight_decay
    warmup_ratio: float = _MATCH_DEFAULTS.warmup_ratio
    ema_decay: float = _MATCH_DEFAULTS.ema_decay
    seed: int = _MATCH_DEFAULTS.seed
    device: str = _MATCH_DEFAULTS.device
    validation_every: int = 10  # every k-th frame is validation


def epochs_to_run(settings: TrainSettings, training_frames: int) -> int:
    """Epochs to train on `training_frames` frames: `settings.epochs`, fewer when they would take more than
    `settings.max_steps` batches, never below one (see `steps_to_run` for a bag whose one epoch is longer)."""
    batches_per_epoch = max(1, math.ceil(training_frames / settings.batch_frames))
    return max(1, min(settings.epochs, math.ceil(settings.max_steps / batches_per_epoch)))


def steps_to_run(settings: TrainSettings, training_frames: int) -> int:
    """Optimizer steps of a training on `training_frames` frames: whole epochs (`epochs_to_run`), except that
    one epoch longer than `settings.max_steps` batches stops there (a long bag: `max_steps` batches of its
    frames in random order, so training time and memory do not grow with the bag)."""
    batches_per_epoch = max(1, math.ceil(training_frames / settings.batch_frames))
    epochs = epochs_to_run(settings, training_frames)
    if epochs == 1 and batches_per_epoch > settings.max_steps:
        return settings.max_steps
    return batches_per_epoch * epochs


def settings_of(config: MatchConfig) -> TrainSettings:
    """The training settings of a match configuration."""
    return narrowed(TrainSettings, config)


def _crops_tensor(crops: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(crops[..., ::-1].copy()).to(device).permute(0, 3, 1, 2).float() / 255.0


def pair_geometry(
    det: DetectionSet, camera_rows: np.ndarray, lidar_rows: np.ndarray, device: torch.device
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Camera boxes (C, 4) px and LiDAR shapes (L, 4) of the rows, or None where the set has none."""
    boxes = (
        torch.from_numpy(det.camera_boxes[camera_rows]).float().to(device)
        if len(det.camera_boxes) == len(det.camera_uv)
        else None
    )
    shapes = (
        torch.from_numpy(det.lidar_shape[lidar_rows]).float().to(device)
        if len(det.lidar_shape) == len(det.lidar_xy)
        else None
    )
    return boxes, shapes


def all_pair_logits(
    model: CommonFeatureDiscriminator,
    det: DetectionSet,
    camera_rows: np.ndarray,
    lidar_rows: np.ndarray,
    branches: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
    image_size: tuple[int, int],
    device: torch.device,
) -> torch.Tensor:
    """(C, L) logits of every camera x LiDAR pair of one frame from the branch outputs
    (z_camera, c_camera, z_lidar, c_lidar) of its C camera and L LiDAR rows."""
    z_c, c_c, z_l, c_l = branches
    count_c, count_l = len(camera_rows), len(lidar_rows)
    uv = torch.from_numpy(det.camera_uv[camera_rows]).float().to(device)
    xy = torch.from_numpy(det.lidar_xy[lidar_rows]).float().to(device)
    boxes, shapes = pair_geometry(det, camera_rows, lidar_rows, device)
    position = model.position(
        uv.repeat_interleave(count_l, 0),
        xy.repeat(count_c, 1),
        image_size,
        boxes.repeat_interleave(count_l, 0) if boxes is not None else None,
        shapes.repeat(count_c, 1) if shapes is not None else None,
    )
    return model.pair_logits(
        position,
        z_l.repeat(count_c, 1),
        z_c.repeat_interleave(count_l, 0),
        c_l.repeat(count_c, 1),
        c_c.repeat_interleave(count_l, 0),
    ).reshape(count_c, count_l)


def chunk_logits(
    model: CommonFeatureDiscriminator,
    data: TrainingData,
    frames: list[int],
    device: torch.device,
    cache: EncodingCache,
    masks: dict[int, np.ndarray],
) -> list[tuple[torch.Tensor, np.ndarray, np.ndarray]]:
    """Per frame of `frames`, the logits (C, L) of its camera x LiDAR pairs with its camera and LiDAR rows, the
    pairs of every frame scored in one pass of the pair head (scored a frame at a time, the head's many small
    tensor calls took about a fifth of CFD inference at 20 objects per frame).

    masks: per frame, the (C, L) bool pairs worth scoring (absent: every pair); the head sees only the rows with a
    plausible pair and every other pair gets the logit -inf (probability 0)."""
    det = data.detections
    frame_rows, kept_c, kept_l = [], [], []
    for frame in frames:
        camera_rows, lidar_rows = det.camera_rows[frame], _lidar_rows(data, frame)
        mask = masks.get(frame)
        keep_c = np.ones(len(camera_rows), bool) if mask is None else mask.any(axis=1)
        keep_l = np.ones(len(lidar_rows), bool) if mask is None else mask.any(axis=0)
        frame_rows.append((camera_rows, lidar_rows, keep_c, keep_l))
        kept_c.append(camera_rows[keep_c])
        kept_l.append(lidar_rows[keep_l])
    rows_c, rows_l = np.concatenate(kept_c), np.concatenate(kept_l)
    z_c, c_c = cache.camera.take(rows_c)
    z_l, c_l = cache.lidar.take(rows_l)
    # pair p of a frame with C x L kept rows is (camera p // L, LiDAR p % L), as `all_pair_logits` lays them out
    start_c, start_l = np.cumsum([0] + [len(r) for r in kept_c]), np.cumsum([0] + [len(r) for r in kept_l])
    pair_c = np.concatenate(
        [start_c[k] + np.repeat(np.arange(len(kept_c[k])), len(kept_l[k])) for k in range(len(frames))]
    )
    pair_l = np.concatenate(
        [start_l[k] + np.tile(np.arange(len(kept_l[k])), len(kept_c[k])) for k in range(len(frames))]
    )
    uv = torch.from_numpy(det.camera_uv[rows_c[pair_c]]).float().to(device)
    xy = torch.from_numpy(det.lidar_xy[rows_l[pair_l]]).float().to(device)
    boxes, shapes = pair_geometry(det, rows_c[pair_c], rows_l[pair_l], device)
    index_c, index_l = torch.from_numpy(pair_c).to(device), torch.from_numpy(pair_l).to(device)
    logits = model.pair_logits(
        model.position(uv, xy, det.image_size, boxes, shapes),
        z_l[index_l],
        z_c[index_c],
        c_l[index_l],
        c_c[index_c],
    )
    out, offset = [], 0
    for (camera_rows, lidar_rows, keep_c, keep_l), frame in zip(frame_rows, frames, strict=True):
        count_c, count_l = int(keep_c.sum()), int(keep_l.sum())
        kept = logits[offset : offset + count_c * count_l].reshape(count_c, count_l)
        offset += count_c * count_l
        mask = masks.get(frame)
        if mask is not None:
            full = torch.full(
                (len(camera_rows), len(lidar_rows)), -torch.inf, dtype=kept.dtype, device=device
            )
            into_c = torch.from_numpy(np.flatnonzero(keep_c)).to(device)
            into_l = torch.from_numpy(np.flatnonzero(keep_l)).to(device)
            full[into_c[:, None], into_l[None, :]] = kept
            kept = full.masked_fill(~torch.from_numpy(mask).to(device), -torch.inf)
        out.append((kept, camera_rows, lidar_rows))
    return out


def _positive_weight(data: TrainingData, training: list[int]) -> float:
    """The loss weight of a "same" pair: differ pairs per same pair over the training frames, 1 to 50."""
    det = data.detections
    positives = sum(
        1
        for f in training
        for c in det.camera_rows[f]
        for lidar_row in _lidar_rows(data, f)
        if (int(c), int(lidar_row)) in data.positives
    )
    pairs_total = sum(len(det.camera_rows[f]) * len(_lidar_rows(data, f)) for f in training)
    return min(50.0, max(1.0, (pairs_total - positives) / max(positives, 1)))


def consecutive_runs(sizes: list[int], most: int, most_items: int | None = None) -> list[tuple[int, int]]:
    """(start, end) index ranges cutting items of `sizes` into runs of consecutive items whose sizes add up to at
    most `most` (an item larger than that is a run of its own), of at most `most_items` items (None: any)."""
    runs: list[tuple[int, int]] = []
    start, total = 0, 0
    for index, size in enumerate(sizes):
        full = most_items is not None and index - start >= most_items
        if index > start and (total + size > most or full):
            runs.append((start, index))
            start, total = index, 0
        total += size
    if sizes:
        runs.append((start, len(sizes)))
    return runs


def crop_groups(frames: np.ndarray, camera_rows: list[np.ndarray], most_crops: int) -> list[np.ndarray]:
    """`frames` (B,) cut into runs of consecutive frames with at most `most_crops` camera rows between them
    (a frame with more is a run of its own): the passes one training batch is computed in."""
    sizes = [len(camera_rows[int(frame)]) for frame in frames]
    return [frames[start:end] for start, end in consecutive_runs(sizes, most_crops)]


def batch_gradient(
    model: CommonFeatureDiscriminator,
    data: TrainingData,
    frames: np.ndarray,
    device: torch.device,
    pos_weight: torch.Tensor,
    most_crops: int,
) -> float:
    """Add the gradient of the loss of batch `frames` (B,) to the model's parameters and return that loss,
    computed in the passes of `crop_groups` (each weighted by its share of the frames), so that one pass
    holds the activations of at most `most_crops` camera crops."""
    loss = 0.0
    for group in crop_groups(frames, data.detections.camera_rows, most_crops):
        part = _batch_loss(model, data, group, device, pos_weight)
        if not part.requires_grad:  # every pair of the group ignored and no class labels: nothing to learn
            continue
        part = part * (len(group) / len(frames))
        part.backward()
        loss += float(part.detach())
    return loss


def _resume(
    checkpoint: Path | None,
    epochs: int,
    model: CommonFeatureDiscriminator,
    ema: CommonFeatureDiscriminator,
    optimizer: torch.optim.Optimizer,
) -> tuple[int, list[dict[str, Any]]]:
    """(The first epoch to train, the history so far): an unfinished checkpoint's states are loaded."""
    if checkpoint is None or not checkpoint.exists():
        return 0, []
    state = load_checkpoint(checkpoint)
    if state.get("finished_epochs", 0) < epochs and state.get("optimizer") is not None:
        model.load_state_dict(state["model_state"])
        ema.load_state_dict(state["ema_state"])
        optimizer.load_state_dict(state["optimizer"])
        return int(state["finished_epochs"]), list(state.get("history", []))
    return 0, []


@fixed_threads
def train_cfd(
    data: TrainingData,
    settings: TrainSettings,
    checkpoint: Path | None = None,
    progress: Progress | None = None,
    config: CFDConfig | None = None,
) -> tuple[CommonFeatureDiscriminator, dict[str, Any]]:
    """Train (or resume from `checkpoint`) and return the EMA model and its validation metrics."""
    torch.manual_seed(settings.seed)
    np.random.seed(settings.seed)
    device = torch_device(settings.device)
    det = data.detections
    config = config or CFDConfig(
        crop_px=data.crops.shape[1] if len(data.crops) else 48,
        sample_points=data.points.shape[1] if len(data.points) else 128,
    )
    model = CommonFeatureDiscriminator(config)
    usable = [f for f in range(det.frames) if len(det.camera_rows[f]) and len(_lidar_rows(data, f))]
    validation = [f for f in usable if f % settings.validation_every == settings.validation_every // 2]
    training = [f for f in usable if f not in set(validation)]
    model.set_reference(reference_homography(data, training))
    model = model.to(device)
    ema = copy.deepcopy(model).eval()
    optimizer = torch.optim.Adam(
        model.parameters(),
        lr=settings.learning_rate,
        betas=(0.937, 0.999),
        weight_decay=settings.weight_decay,
    )
    if not training:
        raise ModelError("no frame has both camera and LiDAR detections to train on")
    batches_per_epoch = math.ceil(len(training) / settings.batch_frames)
    epochs = epochs_to_run(settings, len(training))
    total_steps = max(1, steps_to_run(settings, len(training)))
    warmup = max(1, int(settings.warmup_ratio * total_steps))
    start_epoch, history = _resume(checkpoint, epochs, model, ema, optimizer)
    pos_weight = torch.tensor(_positive_weight(data, training), device=device)
    rng = np.random.default_rng(settings.seed)
    started = time.perf_counter()
    step = start_epoch * batches_per_epoch
    metrics: dict[str, Any] = {}
    for epoch in range(start_epoch, epochs):
        model.train()
        order = rng.permutation(training)
        epoch_loss, seen = 0.0, 0
        for batch_start in range(0, len(order), settings.batch_frames):
            if step >= total_steps:  # one long epoch, cut at max_steps
                break
            frames = order[batch_start : batch_start + settings.batch_frames]
            for group in optimizer.param_groups:
                group["lr"] = settings.learning_rate * learning_rate_scale(step, warmup, total_steps)
            optimizer.zero_grad()
            batch_loss = batch_gradient(model, data, frames, device, pos_weight, settings.batch_crops)
            optimizer.step()
            ema_update(ema, model, settings.ema_decay, step)
            epoch_loss += batch_loss * len(frames)
            seen += len(frames)
            step += 1
        metrics = evaluate_cfd(ema, data, validation, device)
        history.append({"epoch": epoch + 1, "loss": epoch_loss / max(seen, 1), **metrics})
        if checkpoint is not None:
            save_checkpoint(checkpoint, ema, config, det.image_size, history, model, optimizer, epoch + 1)
        if progress:
            progress(epoch + 1, epochs)
    if checkpoint is not None:
        save_checkpoint(
            checkpoint, ema, config, det.image_size, history, None, None, len(history), final=True
        )
    return ema, {
        "history": history,
        "steps": step,
        "validation": metrics,
        "train_frames": len(training),
        "validation_frames": len(validation),
        "validation_frame_list": [int(f) for f in validation],
        "seconds": round(time.perf_counter() - started, 2),
    }


def reference_homography(data: TrainingData, frames: list[int]) -> np.ndarray | None:
    """The CFD's reference H: a robust fit to the positive pairs of `frames` (None below 8 pairs or
    when they cannot determine a homography; the residual features are then off)."""
    from calibrefine_cli.errors import DegenerateError
    from calibrefine_cli.geometry.homography import fit_homography

    det = data.detections
    chosen = {int(c) for f in frames for c in det.camera_rows[f]}
    pairs = [(c, lidar_row) for c, lidar_row in sorted(data.positives) if c in chosen]
    if len(pairs) < 8:
        return None
    camera = np.array([c for c, _ in pairs])
    lidar = np.array([lidar_row for _, lidar_row in pairs])
    try:
        fit = fit_homography(
            det.lidar_xy[lidar], det.camera_uv[camera], threshold_px=25.0 * det.image_size[0] / 1920.0
        )
    except DegenerateError:
        return None
    return np.asarray(fit.H, float)


def _lidar_rows(data: TrainingData, frame: int) -> np.ndarray:
    return data.lidar_candidates[frame] if data.lidar_candidates else data.detections.lidar_rows[frame]


def _batch_loss(
    model: CommonFeatureDiscriminator,
    data: TrainingData,
    frames: np.ndarray,
    device: torch.device,
    pos_weight: torch.Tensor,
) -> torch.Tensor:
    """The training loss (a scalar tensor) of `frames` (B,): per frame the weighted pair cross-entropy and the
    contrastive term over its pairs not ignored, their mean, plus the class terms of the rows with a known class."""
    det = data.detections
    camera_rows = np.concatenate([det.camera_rows[f] for f in frames])
    lidar_rows = np.concatenate([_lidar_rows(data, f) for f in frames])
    z_c, c_c = model.encode_images(_crops_tensor(data.crops[camera_rows], device))
    z_l, c_l = model.encode_points(torch.from_numpy(data.points[lidar_rows]).to(device))
    cache_c = {int(r): i for i, r in enumerate(camera_rows)}
    cache_l = {int(r): i for i, r in enumerate(lidar_rows)}
    losses = []
    for frame in frames:
        rows_c, rows_l = det.camera_rows[frame], _lidar_rows(data, frame)
        index_c = torch.tensor([cache_c[int(r)] for r in rows_c], device=device)
        index_l = torch.tensor([cache_l[int(r)] for r in rows_l], device=device)
        zc, zl = z_c[index_c], z_l[index_l]
        logits = all_pair_logits(
            model, det, rows_c, rows_l, (zc, c_c[index_c], zl, c_l[index_l]), det.image_size, device
        ).reshape(-1)
        labels = torch.tensor(
            [
                [1.0 if (int(c), int(lidar_row)) in data.positives else 0.0 for lidar_row in rows_l]
                for c in rows_c
            ],
            device=device,
        ).reshape(-1)
        weight = torch.tensor(
            [
                [0.0 if (int(c), int(lidar_row)) in data.ignored else 1.0 for lidar_row in rows_l]
                for c in rows_c
            ],
            device=device,
        ).reshape(-1)
        if float(weight.sum()) == 0:
            continue
        bce = nn.functional.binary_cross_entropy_with_logits(
            logits, labels, pos_weight=pos_weight, reduction="none"
        )
        losses.append((bce * weight).sum() / weight.sum())
        distance = torch.cdist(
            nn.functional.normalize(zc, dim=-1), nn.functional.normalize(zl, dim=-1)
        ).reshape(-1)
        contrastive = labels * distance**2 + (1 - labels) * torch.clamp(0.8 - distance, min=0) ** 2
        losses.append(0.5 * (contrastive * weight).sum() / weight.sum())
    loss = torch.stack(losses).mean() if losses else torch.zeros((), device=device)
    known_c = torch.from_numpy(data.camera_class[camera_rows]).to(device)
    known_l = torch.from_numpy(data.lidar_class[lidar_rows]).to(device)
    if (known_c >= 0).any():
        loss = loss + 0.3 * nn.functional.cross_entropy(c_c[known_c >= 0], known_c[known_c >= 0])
    if (known_l >= 0).any():
        loss = loss + 0.3 * nn.functional.cross_entropy(c_l[known_l >= 0], known_l[known_l >= 0])
    return loss


class _EncodedRows:
    """Branch outputs of sorted unique `rows`, encoded in fixed batches of `batch_size` consecutive rows
    when a frame first asks for one of them, and dropped once no later frame needs them: the same batches
    (so the same values) as encoding every row up front, in memory that does not grow with the bag."""

    def __init__(
        self,
        rows: np.ndarray,
        encode: Callable[[np.ndarray], tuple[torch.Tensor, ...]],
        batch_size: int,
    ) -> None:
        self.rows, self.encode, self.batch_size = rows, encode, batch_size
        self.batches: dict[int, tuple[torch.Tensor, ...]] = {}
        self.empty: tuple[torch.Tensor, ...] | None = None  # (0, D) outputs, for a frame that needs no row

    def take(self, wanted: np.ndarray) -> tuple[torch.Tensor, ...]:
        """The outputs (one tensor per branch output, (len(wanted), D)) of rows `wanted` (all in `rows`)."""
        positions = np.searchsorted(self.rows, wanted)
        needed = np.unique(positions // self.batch_size)
        for batch in needed:
            if batch not in self.batches:
                first = int(batch) * self.batch_size
                self.batches[int(batch)] = self.encode(self.rows[first : first + self.batch_size])
                self.empty = tuple(output[:0] for output in self.batches[int(batch)])
        if not len(needed):
            if self.empty is None:
                self.empty = tuple(output[:0] for output in self.encode(self.rows[: self.batch_size]))
            return self.empty
        # every batch but the last of all is full, and the last sorts last: local index = rank * size + offset
        local = torch.from_numpy(
            np.searchsorted(needed, positions // self.batch_size) * self.batch_size
            + positions % self.batch_size
        )
        outputs = zip(*(self.batches[int(batch)] for batch in needed), strict=True)
        return tuple(torch.cat(parts)[local.to(parts[0].device)] for parts in outputs)

    def release_below(self, row: int) -> None:
        """Drop the batches whose rows all lie below `row`."""
        end = int(np.searchsorted(self.rows, row))
        for batch in [b for b in self.batches if (b + 1) * self.batch_size <= end]:
            del self.batches[batch]


@dataclass
class EncodingCache:
    """The camera and LiDAR branch outputs of the rows a scoring pass needs (see `encoding_cache`)."""

    camera: _EncodedRows
    lidar: _EncodedRows


@torch.no_grad()
def encoding_cache(
    model: CommonFeatureDiscriminator,
    data: TrainingData,
    frames: list[int],
    device: torch.device,
    batch_size: int = 64,
    plausible: dict[int, np.ndarray] | None = None,
) -> EncodingCache:
    """Branch outputs of every camera and LiDAR row of `frames`, encoded on demand in batches of `batch_size`
    (64: the activations of a batch stay in cache; 1.5x faster on 2 cores than 256) by the eval-mode model,
    its image encoder with BatchNorm folded into the convolutions (`folded_for_inference`).

    plausible: per frame, the (C, L) bool pairs worth scoring; a row with none is not encoded."""
    det = data.detections
    image_encoder = folded_for_inference(model.image) if not model.training else model.image
    camera_parts, lidar_parts = [], []
    for f in frames:
        camera_rows, lidar_rows = det.camera_rows[f], _lidar_rows(data, f)
        mask = plausible.get(f) if plausible is not None else None
        camera_parts.append(camera_rows if mask is None else camera_rows[mask.any(axis=1)])
        lidar_parts.append(lidar_rows if mask is None else lidar_rows[mask.any(axis=0)])
    camera = np.unique(np.concatenate(camera_parts or [np.zeros(0, np.int64)]))
    lidar = np.unique(np.concatenate(lidar_parts or [np.zeros(0, np.int64)]))
    return EncodingCache(
        _EncodedRows(camera, lambda r: image_encoder(_crops_tensor(data.crops[r], device)), batch_size),
        _EncodedRows(
            lidar, lambda r: model.encode_points(torch.from_numpy(data.points[r]).to(device)), batch_size
        ),
    )


PairFilter = Callable[[int, np.ndarray, np.ndarray], np.ndarray]


@fixed_threads
@torch.no_grad()
def score_frames(
    model: CommonFeatureDiscriminator,
    data: TrainingData,
    frames: list[int],
    device: torch.device,
    plausible: PairFilter | None = None,
    most_frames: int = 32,
    most_pairs: int = 16384,
) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Same-probabilities (C, L) per frame with the camera and LiDAR rows: crops and point sets encoded in
    batches (`encoding_cache`), then the pairs of up to `most_frames` consecutive frames scored at once
    (`chunk_logits`), at most `most_pairs` pairs per pass (some 70 MB of head inputs and activations, reached only
    where every pair of a crowded bag is scored; a frame with more is a pass of its own). Passes of 32 frames ran
    faster than passes cut by a smaller pair budget (1,024 to 4,096) on 300-frame 20-object bags.

    plausible(frame, camera rows, LiDAR rows) -> (C, L) bool: the pairs that geometry allows (e.g. near the
    prior homography); the others get probability 0 without the network, and a detection with no plausible
    partner is not encoded at all. None: every pair is scored."""
    model.eval()
    scored = [f for f in frames if len(data.detections.camera_rows[f]) and len(_lidar_rows(data, f))]
    masks = (
        {f: plausible(f, data.detections.camera_rows[f], _lidar_rows(data, f)) for f in scored}
        if plausible is not None
        else {}
    )
    cache = encoding_cache(model, data, scored, device, plausible=masks if plausible is not None else None)
    # the lowest camera and LiDAR row any frame from here on needs: encodings below it are dropped
    lowest_camera = _suffix_minimum([data.detections.camera_rows[f] for f in scored])
    lowest_lidar = _suffix_minimum([_lidar_rows(data, f) for f in scored])
    pairs = [
        int(masks[f].any(axis=1).sum() * masks[f].any(axis=0).sum())
        if f in masks
        else len(data.detections.camera_rows[f]) * len(_lidar_rows(data, f))
        for f in scored
    ]
    out = {}
    for start, end in consecutive_runs(pairs, most_pairs, most_frames):
        chunk = scored[start:end]
        for frame, (logits, rows_c, rows_l) in zip(
            chunk, chunk_logits(model, data, chunk, device, cache, masks), strict=True
        ):
            out[frame] = (torch.sigmoid(logits).cpu().numpy(), rows_c, rows_l)
        cache.camera.release_below(lowest_camera[end])
        cache.lidar.release_below(lowest_lidar[end])
    return out


def _suffix_minimum(rows_per_frame: list[np.ndarray]) -> np.ndarray:
    """(F + 1,) the smallest row of frames i.. for each i (a huge value past the last frame)."""
    lowest = np.array(
        [rows.min() if len(rows) else np.iinfo(np.int64).max for rows in rows_per_frame]
        + [np.iinfo(np.int64).max],
        np.int64,
    )
    return np.minimum.accumulate(lowest[::-1])[::-1]


def select_matches(
    probabilities: np.ndarray, threshold: float, penalty: np.ndarray | None = None
) -> list[tuple[int, int]]:
    """One-to-one matches (camera index, lidar index) greedily among the pairs with probability >= `threshold`
    (C, L): by probability, or with `penalty` (C, L, logits) in order of logit - penalty."""
    if penalty is None:
        return greedy_match(1.0 - probabilities, 1.0 - threshold)
    key = logit(probabilities) - penalty
    return greedy_match(np.where(probabilities >= threshold, -key, np.inf), float(np.finfo(float).max))


def tune_threshold(
    scores: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
    positives: set[tuple[int, int]],
    ignored: set[tuple[int, int]] | None = None,
    penalties: dict[int, np.ndarray] | None = None,
) -> tuple[float, float]:
    """The same-probability threshold whose one-to-one matches best agree with the labels (F1), and that F1.

    scores: per frame (probabilities (C, L), camera rows, lidar rows), e.g. from `score_frames` on validation frames.
    penalties: per frame (C, L) logits, the order `select_matches` takes pairs in (None: by probability).
    """
    best = (0.5, -1.0)
    for threshold in np.round(np.linspace(0.05, 0.95, 19), 2):
        found = predicted = wanted = 0
        for frame, (probabilities, rows_c, rows_l) in scores.items():
            labels = np.array([[(int(c), int(r)) in positives for r in rows_l] for c in rows_c])
            wanted += int(labels.sum())
            penalty = penalties.get(frame) if penalties is not None else None
            matches = [
                (i, j)
                for i, j in select_matches(probabilities, float(threshold), penalty)
                if not ignored or (int(rows_c[i]), int(rows_l[j])) not in ignored
            ]
            predicted += len(matches)
            found += sum(int(labels[i, j]) for i, j in matches)
        f1 = 2 * found / (predicted + wanted) if predicted + wanted else 0.0
        if f1 > best[1]:
            best = (float(threshold), f1)
    return best


@torch.no_grad()
def evaluate_cfd(
    model: CommonFeatureDiscriminator, data: TrainingData, frames: list[int], device: torch.device
) -> dict[str, float]:
    """Binary accuracy, class accuracies, match top-1 (share of the true pairs among the one-to-one greedy
    matches at 0.5) and ranking top-1 (share of the camera objects with a true partner whose best-scoring
    candidate is that partner) on `frames` (labels from `data`)."""
    scores = score_frames(model, data, frames, device)
    correct = total = 0
    found = wanted = ranked_first = 0
    for probabilities, rows_c, rows_l in scores.values():
        labels = np.array(
            [[(int(c), int(lidar_row)) in data.positives for lidar_row in rows_l] for c in rows_c]
        ).reshape(len(rows_c), len(rows_l))
        correct += int(((probabilities >= 0.5) == labels).sum())
        total += labels.size
        wanted += int(labels.sum())
        for i, j in select_matches(probabilities, 0.5):
            found += int(labels[i, j])
        with_partner = labels.any(axis=1)
        if with_partner.any():
            best = probabilities[with_partner].argmax(axis=1)
            ranked_first += int(labels[with_partner][np.arange(len(best)), best].sum())
    det = data.detections
    camera_rows = np.concatenate([det.camera_rows[f] for f in frames]) if frames else np.zeros(0, np.int64)
    lidar_rows = np.concatenate([_lidar_rows(data, f) for f in frames]) if frames else np.zeros(0, np.int64)
    accuracy = {
        "binary_accuracy": correct / total if total else float("nan"),
        "match_top1": found / wanted if wanted else float("nan"),
        # retrieval top-1: camera objects with a true partner whose best-scoring LiDAR candidate is that partner
        "ranking_top1": ranked_first / wanted if wanted else float("nan"),
    }
    for name, rows, classes, encode in (
        (
            "image_class_accuracy",
            camera_rows,
            data.camera_class,
            lambda r: model.encode_images(_crops_tensor(data.crops[r], device))[1],
        ),
        (
            "lidar_class_accuracy",
            lidar_rows,
            data.lidar_class,
            lambda r: model.encode_points(torch.from_numpy(data.points[r]).to(device))[1],
        ),
    ):
        known = rows[classes[rows] >= 0] if len(rows) else rows
        if len(known) == 0:
            accuracy[name] = float("nan")
            continue
        predicted = (
            torch.cat([encode(known[i : i + 256]).argmax(-1) for i in range(0, len(known), 256)])
            .cpu()
            .numpy()
        )
        accuracy[name] = float((predicted == classes[known]).mean())
    return accuracy


def save_checkpoint(
    path: Path,
    ema: CommonFeatureDiscriminator,
    config: CFDConfig,
    image_size: tuple[int, int],
    history: list[dict[str, Any]],
    model: nn.Module | None,
    optimizer: torch.optim.Optimizer | None,
    finished_epochs: int,
    final: bool = False,
) -> None:

    payload = {
        "format": CHECKPOINT_FORMAT,
        "config": config.to_dict(),
        "image_size": list(image_size),
        "ema_state": ema.state_dict(),
        "model_state": model.state_dict() if model is not None else None,
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "history": history,
        "finished_epochs": finished_epochs,
        "final": final,
    }
    save_torch_payload(payload, path)


CHECKPOINT_FORMAT = "calibrefine-cfd-2"  # 2: the model holds its reference homography


def load_checkpoint(path: Path) -> dict[str, Any]:
    path = resolve_model(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such CFD checkpoint; train one with `calib match train`")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:
        raise ModelError(
            f"{path}: not a readable checkpoint ({str(error).splitlines()[0][:120]}); retrain it"
        ) from error
    found = state.get("format") if isinstance(state, dict) else None
    if found == "calibrefine-cfd-1":
        raise ModelError(
            f"{path}: a CFD checkpoint of an older calibrefine (format calibrefine-cfd-1, no reference "
            "homography); retrain it with `calib match train`"
        )
    if found != CHECKPOINT_FORMAT:
        raise ModelError(f"{path}: not a calibrefine CFD checkpoint (format {found or '?'})")
    return state


def load_model(path: Path, device: str = "cpu") -> tuple[CommonFeatureDiscriminator, dict[str, Any]]:
    """The EMA model of a checkpoint; a mismatch between weights and config is a ModelError."""
    state = load_checkpoint(path)
    try:
        config = CFDConfig(**state["config"])
        model = CommonFeatureDiscriminator(config)
        model.load_state_dict(state["ema_state"])
    except (TypeError, RuntimeError, KeyError) as error:
        raise ModelError(
            f"{path}: checkpoint weights do not fit its configuration ({str(error).splitlines()[0][:160]}); retrain it"
        ) from error
    return model.to(torch_device(device)).eval(), state
