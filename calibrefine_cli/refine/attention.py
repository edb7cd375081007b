"""Attention-based refinement (paper section "Attention-based Refinement Process"), in plain torch.

Per frame: a Vision Transformer over the resized image (patch embedding, multi-head self-attention
blocks, average pooling) gives z_ViT (d,). Cross-attention takes the image points (camera box centers,
with box sizes) as queries, the LiDAR points projected by the current H as keys and their 3D
coordinates as values: A_cross (N, d); the attention logits carry a learnt distance bias, so that a query
attends to the projected points near it. Each query's [z_ViT, A_cross_i, o_i] goes through a shared MLP, where
o_i embeds where its attention lands relative to it (the attention-weighted projected LiDAR position minus
the image point); the result is averaged over the frame's queries and a linear head regresses 9 values
theta. The correction is

    H_delta = N^-1 (I + s * reshape(theta)) N,    H* = H x H_delta,

where N normalizes LiDAR ground coordinates (centre and scale of the bag's LiDAR objects) and s is a
fixed step (`correction_scale`); the head starts at zero, so an untrained model gives H_delta = I.

Training is self-supervised: the loss is the mean squared reprojection error between H*-projected
LiDAR centers and the image points they are matched to under H (greedy, within a gate), with no labels,
each pair weighted so that every image block counts alike (busy lanes would otherwise pull H* their way).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from calibrefine_cli.config import AttentionConfig
from calibrefine_cli.errors import DegenerateError, ModelError
from calibrefine_cli.learning import (
    ema_update,
    fixed_threads,
    learning_rate_scale,
    save_torch_payload,
    torch_device,
)

Progress = Callable[[int, int], None]
FORMAT = "calibrefine-attention-3"


_DEFAULTS = AttentionConfig()


@dataclass(frozen=True)
class AttentionModelConfig:
    """The model's shape, saved with its weights; the defaults are `AttentionConfig`'s (`narrowed` takes a
    configuration's values)."""

    image_size: int = _DEFAULTS.image_size  # pixels: square side of the ViT input
    patch: int = _DEFAULTS.patch  # pixels: patch side
    width: int = _DEFAULTS.width  # token dimension d
    depth: int = _DEFAULTS.depth  # self-attention blocks
    heads: int = _DEFAULTS.heads
    tokens: int = _DEFAULTS.tokens  # most image points (queries) and LiDAR points (keys) per frame
    correction_scale: float = 0.05  # s: step of the normalized correction per unit of theta
    # normalized image units (u and v each span -1..1): the cross-attention logits of a query's image point and a
    # key's projected point start with the bias -|q - k|^2 / (2 locality^2), per head, learnt from there; 0: none
    locality: float = _DEFAULTS.locality
    # o_i: attended projected position minus the image point, times this
    offset_scale: float = _DEFAULTS.offset_scale

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class VisionTransformer(nn.Module):
    """Patch embedding + `depth` pre-norm self-attention blocks + average pooling: (B, 3, S, S) -> (B, d)."""

    def __init__(self, config: AttentionModelConfig) -> None:
        super().__init__()
        if config.image_size % config.patch:
            raise ModelError(
                f"image size {config.image_size} is not a multiple of the patch size {config.patch}"
            )
        patches = (config.image_size // config.patch) ** 2
        self.embed = nn.Conv2d(3, config.width, config.patch, stride=config.patch)
        self.position = nn.Parameter(torch.randn(1, patches, config.width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            config.width, config.heads, 2 * config.width, dropout=0.0, batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(layer, config.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(config.width)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        tokens = self.embed(images).flatten(2).transpose(1, 2) + self.position
        return self.norm(self.blocks(tokens)).mean(dim=1)


def _mlp(inputs: int, width: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, width), nn.GELU(), nn.Linear(width, width))


class AttentionRefiner(nn.Module):
    """ViT + cross-attention -> theta (B, 9); see the module docstring."""

    def __init__(self, config: AttentionModelConfig) -> None:
        super().__init__()
        self.config = config
        self.vit = VisionTransformer(config)
        self.query = _mlp(4, config.width)  # image point (u, v) and box size (w, h), normalized
        self.key = _mlp(2, config.width)  # projected LiDAR point (u', v'), normalized
        self.value = _mlp(3, config.width)  # LiDAR 3D coordinates, normalized
        self.cross = nn.MultiheadAttention(config.width, config.heads, batch_first=True)
        # per-head log of the locality bias's weight 1 / (2 locality^2)
        self.log_locality = nn.Parameter(
            torch.full((config.heads,), -2.0 * math.log(config.locality) - math.log(2.0))
            if config.locality > 0
            else torch.zeros(0)
        )
        self.cross_norm = nn.LayerNorm(config.width)
        self.offset = _mlp(2, config.width)  # attended projected position minus the query's own (u, v)
        self.fuse = nn.Sequential(
            nn.Linear(3 * config.width, config.width),
            nn.GELU(),
            nn.Linear(config.width, config.width),
            nn.GELU(),
        )
        self.head = nn.Linear(config.width, 9)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def locality_bias(
        self, queries: torch.Tensor, keys: torch.Tensor, key_mask: torch.Tensor
    ) -> torch.Tensor | None:
        """(B x heads, N, M) additive cross-attention logits -w_h |q - k|^2 (-inf on padded keys), or None
        without a locality bias; queries (B, N, >= 2) and keys (B, M, 2) in normalized image units."""
        if self.config.locality <= 0:
            return None
        distance = ((queries[:, :, None, :2] - keys[:, None, :, :]) ** 2).sum(-1)
        bias = -self.log_locality.exp()[None, :, None, None] * distance[:, None]
        bias = bias.masked_fill(~key_mask[:, None, None, :], float("-inf"))
        return bias.reshape(-1, *distance.shape[1:])

    def forward(
        self,
        images: torch.Tensor,
        queries: torch.Tensor,
        query_mask: torch.Tensor,
        keys: torch.Tensor,
        values: torch.Tensor,
        key_mask: torch.Tensor,
    ) -> torch.Tensor:
        """theta (B, 9) from images (B, 3, S, S), queries (B, N, 4), keys (B, M, 2), values (B, M, 3); masks True = valid."""
        z_vit = self.vit(images)
        q = self.query(queries)
        bias = self.locality_bias(queries, keys, key_mask)
        attended, weights_cross = self.cross(
            q,
            self.key(keys),
            self.value(values),
            key_padding_mask=None if bias is not None else ~key_mask,
            attn_mask=bias,
            need_weights=True,
        )
        a_cross = self.cross_norm(attended + q)
        # where each query's attention lands relative to the query itself: the attention-weighted projected
        # LiDAR position minus the image point, in normalized image units (10 px = 0.0104 at 1920 px), scaled up
        # (offset_scale 300: 10 px -> 3.1) so that the per-frame corrections can follow it
        offset = self.offset(self.config.offset_scale * (weights_cross @ keys - queries[..., :2]))
        fused = self.fuse(
            torch.cat([z_vit[:, None, :].expand(-1, a_cross.shape[1], -1), a_cross, offset], dim=2)
        )
        weights = query_mask.float()[:, :, None]
        pooled = (fused * weights).sum(dim=1) / weights.sum(dim=1).clamp(min=1.0)
        return self.head(pooled)


def lidar_normalization(xy: np.ndarray) -> np.ndarray:
    """(3, 3) N mapping LiDAR ground points (K, 2) [m] to zero mean and unit mean distance."""
    center = xy.mean(axis=0)
    scale = 1.0 / max(float(np.linalg.norm(xy - center, axis=1).mean()), 1e-6)
    return np.array([[scale, 0.0, -scale * center[0]], [0.0, scale, -scale * center[1]], [0.0, 0.0, 1.0]])


def corrected_homographies(
    H: torch.Tensor, normalization: torch.Tensor, theta: torch.Tensor, step: float
) -> torch.Tensor:
    """H* = H N^-1 (I + step * theta) N for theta (B, 9); returns (B, 3, 3)."""
    delta = torch.eye(3, dtype=theta.dtype, device=theta.device) + step * theta.reshape(-1, 3, 3)
    return H @ torch.linalg.inv(normalization) @ delta @ normalization


def project_torch(H: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Pixels (B, K, 2) of LiDAR points xy (B, K, 2) under H (B, 3, 3)."""
    homogeneous = torch.cat([xy, torch.ones_like(xy[..., :1])], dim=-1) @ H.transpose(1, 2)
    w = homogeneous[..., 2:3]
    w = torch.where(w.abs() < 1e-9, torch.full_like(w, 1e-9), w)
    return homogeneous[..., :2] / w


@dataclass
class AttentionData:
    """Per-frame inputs, padded. F frames; N query slots, M key slots, P pair slots."""

    frames: np.ndarray  # (F,) frame index of each row
    images: np.ndarray  # (F, 3, S, S) uint8 RGB
    queries: np.ndarray  # (F, N, 4) float32: (u, v) / size * 2 - 1, (w, h) / width
    query_mask: np.ndarray  # (F, N) bool
    lidar_xy: np.ndarray  # (F, M, 2) float64, metres
    lidar_z: np.ndarray  # (F, M) float64, metres
    key_mask: np.ndarray  # (F, M) bool
    pair_lidar: np.ndarray  # (F, P) int64 slot of the matched LiDAR point
    pair_uv: np.ndarray  # (F, P, 2) float64, pixels of the matched image point
    pair_mask: np.ndarray  # (F, P) bool
    image_size: tuple[int, int]  # (width, height) of the original images, pixels
    normalization: np.ndarray = field(default_factory=lambda: np.eye(3))  # (3, 3) N over LiDAR ground points
    pair_weight: np.ndarray | None = None  # (F, P) float64 weight of each pair in loss and judge (None: 1)

    def weights(self) -> np.ndarray:
        """(F, P) pair weights (ones when none were given), 0 on empty slots."""
        weight = np.ones(self.pair_mask.shape) if self.pair_weight is None else self.pair_weight
        return np.where(self.pair_mask, weight, 0.0)

    def __len__(self) -> int:
        return len(self.frames)

    def subset(self, rows: np.ndarray) -> AttentionData:
        return AttentionData(
            self.frames[rows],
            self.images[rows],
            self.queries[rows],
            self.query_mask[rows],
            self.lidar_xy[rows],
            self.lidar_z[rows],
            self.key_mask[rows],
            self.pair_lidar[rows],
            self.pair_uv[rows],
            self.pair_mask[rows],
            self.image_size,
            self.normalization,
            None if self.pair_weight is None else self.pair_weight[rows],
        )


@dataclass(frozen=True)
class AttentionSettings:
    """How the attention model trains; the shared defaults are `AttentionConfig`'s."""

    epochs: int = _DEFAULTS.epochs
    batch_size: int = _DEFAULTS.batch_size
    learning_rate: float = _DEFAULTS.learning_rate
    weight_decay: float = 5e-4
    warmup_ratio: float = 0.05
    ema_decay: float = 0.99
    seed: int = _DEFAULTS.seed
    device: str = _DEFAULTS.device
    min_pairs: int = 20  # fewer matched points than this over the training frames: DegenerateError


class _Batch:
    """Tensors of a batch of rows, with keys projected by H and values normalized."""

    def __init__(self, data: AttentionData, rows: np.ndarray, H: np.ndarray, device: torch.device) -> None:
        width, height = data.image_size
        size = np.array([width, height], float)
        N = data.normalization
        xy = data.lidar_xy[rows]
        homogeneous = np.concatenate([xy, np.ones((*xy.shape[:2], 1))], axis=2)
        projected = homogeneous @ H.T
        with np.errstate(divide="ignore", invalid="ignore"):
            keys = projected[..., :2] / projected[..., 2:3]
        keys = np.clip(np.nan_to_num(keys / size * 2.0 - 1.0, nan=0.0), -3.0, 3.0)
        normalized = (homogeneous @ N.T)[..., :2]
        values = np.concatenate([normalized, data.lidar_z[rows][..., None] / 5.0], axis=2)

        def tensor(array: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(array), dtype=dtype, device=device)

        self.images = tensor(data.images[rows]) / 255.0
        self.queries = tensor(data.queries[rows])
        self.query_mask = tensor(data.query_mask[rows], torch.bool)
        self.keys = tensor(keys)
        self.values = tensor(values)
        self.key_mask = tensor(data.key_mask[rows], torch.bool)
        self.pair_xy = tensor(np.take_along_axis(xy, data.pair_lidar[rows][..., None], axis=1), torch.float64)
        self.pair_uv = tensor(data.pair_uv[rows], torch.float64)
        self.pair_mask = tensor(data.pair_mask[rows], torch.bool)
        self.pair_weight = tensor(data.weights()[rows], torch.float64)
        # a frame with no LiDAR key would make attention undefined: give it one masked-in dummy key
        empty = ~self.key_mask.any(dim=1)
        if bool(empty.any()):
            self.key_mask[empty, 0] = True


def _theta(model: AttentionRefiner, batch: _Batch) -> torch.Tensor:
    return model(batch.images, batch.queries, batch.query_mask, batch.keys, batch.values, batch.key_mask)


def _pair_errors(H_star: torch.Tensor, batch: _Batch) -> torch.Tensor:
    """(B, P) pixel distances of the matched pairs under H* (masked slots are 0)."""
    distance = torch.linalg.norm(project_torch(H_star, batch.pair_xy) - batch.pair_uv, dim=-1)
    return torch.where(batch.pair_mask, distance, torch.zeros_like(distance))


@fixed_threads
def train_attention(
    data: AttentionData,
    H: np.ndarray,
    config: AttentionModelConfig,
    settings: AttentionSettings,
    train_rows: np.ndarray,
    progress: Progress | None = None,
    start: AttentionRefiner | None = None,
    gate_px: float = 40.0,
) -> tuple[AttentionRefiner, list[dict[str, float]]]:
    """Self-supervised training on `train_rows`; returns the EMA model and the per-epoch loss history.

    `start` warm-starts from an earlier model (periodic updates). The loss is the weighted mean squared
    pixel error (`AttentionData.pair_weight`) divided by gate_px^2, so its scale does not depend on the
    image size.
    """
    pairs = int(data.pair_mask[train_rows].sum())
    if pairs < settings.min_pairs:
        raise DegenerateError(
            f"attention refinement needs at least {settings.min_pairs} matched points on its training frames, got {pairs}; "
            "record more frames or widen --gate"
        )
    torch.manual_seed(settings.seed)
    device = torch_device(settings.device)
    model = copy.deepcopy(start) if start is not None else AttentionRefiner(config)
    model = model.to(device).train()
    ema = copy.deepcopy(model).eval()
    optimizer = torch.optim.Adam(
        model.parameters(),
        lr=settings.learning_rate,
        betas=(0.937, 0.999),
        weight_decay=settings.weight_decay,
    )
    H_tensor = torch.as_tensor(H, dtype=torch.float64, device=device)[None]
    normalization = torch.as_tensor(data.normalization, dtype=torch.float64, device=device)
    rng = np.random.default_rng(settings.seed)
    steps_per_epoch = math.ceil(len(train_rows) / settings.batch_size)
    total = max(1, steps_per_epoch * settings.epochs)
    warmup = max(1, int(settings.warmup_ratio * total))
    history: list[dict[str, float]] = []
    step = 0
    for epoch in range(settings.epochs):
        model.train()
        epoch_loss, epoch_pairs = 0.0, 0
        order = train_rows[rng.permutation(len(train_rows))]
        for begin in range(0, len(order), settings.batch_size):
            rows = order[begin : begin + settings.batch_size]
            batch = _Batch(data, rows, H, device)
            count = int(batch.pair_mask.sum())
            if count == 0:
                continue
            for group in optimizer.param_groups:
                group["lr"] = settings.learning_rate * learning_rate_scale(step, warmup, total)
            theta = _theta(model, batch).double()
            H_star = corrected_homographies(H_tensor, normalization, theta, config.correction_scale)
            weighted = batch.pair_weight * _pair_errors(H_star, batch) ** 2
            loss = weighted.sum() / batch.pair_weight.sum() / gate_px**2
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            ema_update(ema, model, settings.ema_decay, step)
            epoch_loss += float(loss.detach()) * count
            epoch_pairs += count
            step += 1
        history.append(
            {
                "epoch": epoch + 1,
                "loss": epoch_loss / max(epoch_pairs, 1),
                "rms_px": math.sqrt(epoch_loss / max(epoch_pairs, 1)) * gate_px,
            }
        )
        if progress:
            progress(epoch + 1, settings.epochs)
    return ema.cpu().eval(), history


@fixed_threads
@torch.no_grad()
def predict_homographies(
    model: AttentionRefiner,
    data: AttentionData,
    H: np.ndarray,
    rows: np.ndarray | None = None,
    device: str = "cpu",
    batch_size: int = 32,
) -> np.ndarray:
    """(R, 3, 3) frame-wise H* for `rows` (default all), each scaled so |H*[2, 2]| = 1 (orientation kept)."""
    rows = np.arange(len(data)) if rows is None else rows
    target_device = torch_device(device)
    model = model.to(target_device).eval()
    H_tensor = torch.as_tensor(H, dtype=torch.float64, device=target_device)[None]
    normalization = torch.as_tensor(data.normalization, dtype=torch.float64, device=target_device)
    out = []
    for begin in range(0, len(rows), batch_size):
        batch = _Batch(data, rows[begin : begin + batch_size], H, target_device)
        theta = _theta(model, batch).double()
        out.append(
            corrected_homographies(H_tensor, normalization, theta, model.config.correction_scale)
            .cpu()
            .numpy()
        )
    stacked = np.concatenate(out) if out else np.zeros((0, 3, 3))
    return stacked / np.abs(stacked[:, 2:3, 2:3])


def save_attention(
    path: Path,
    model: AttentionRefiner,
    H_base: np.ndarray,
    normalization: np.ndarray,
    image_size: tuple[int, int],
    history: list[dict[str, float]],
) -> None:

    payload = {
        "format": FORMAT,
        "config": model.config.to_dict(),
        "state": model.state_dict(),
        "H_base": np.asarray(H_base).tolist(),
        "normalization": np.asarray(normalization).tolist(),
        "image_size": list(image_size),
        "history": history,
    }
    save_torch_payload(payload, path)


def load_attention(path: Path) -> tuple[AttentionRefiner, dict[str, Any]]:
    """The model of an attention checkpoint and its payload; unreadable or mismatched files are a ModelError."""
    if not path.is_file():
        raise ModelError(f"{path}: no such attention checkpoint; run `calib refine --attention` to train one")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:
        raise ModelError(
            f"{path}: not a readable checkpoint ({str(error).splitlines()[0][:120]}); retrain it"
        ) from error
    if not isinstance(state, dict) or not str(state.get("format", "")).startswith("calibrefine-attention"):
        raise ModelError(f"{path}: not a calibrefine attention checkpoint")
    if state["format"] != FORMAT:
        raise ModelError(
            f"{path}: attention checkpoint format {state['format']}, this version reads {FORMAT}; "
            "retrain it with `calib refine --attention --force`"
        )
    try:
        model = AttentionRefiner(AttentionModelConfig(**state["config"]))
        model.load_state_dict(state["state"])
    except (TypeError, RuntimeError, KeyError) as error:
        raise ModelError(
            f"{path}: checkpoint weights do not fit its configuration ({str(error).splitlines()[0][:160]}); retrain it"
        ) from error
    return model.eval(), state
