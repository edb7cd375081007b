"""The Common Feature Discriminator (paper Fig. 2a), in plain torch.

Image branch: a ResNet-style residual encoder over each crop -> 128-d embedding + class logits.
LiDAR branch: a PointNet++-style encoder (two set-abstraction levels: farthest point sampling, ball
query, shared MLP, max pool; then a global level) -> 128-d embedding + class logits.
Pair head: [position features; z_L; z_C; softmax(c_L); softmax(c_C)] -> FFN -> sigmoid (same/differ).
Position features are the paper's relative position delta_p = (u - x, v - y) computed on normalized
centers (u / W, v / H, x / R, y / R, R = range scale), plus those normalized centers themselves, and the
same relative position taken in one frame: the camera center minus the LiDAR center projected by the
model's reference homography (fitted to its training pairs and stored with the weights), which turns
"is this LiDAR object where this camera object is?" into a small residual the FFN reads directly.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

NUM_CLASSES = 5
POSITION_FEATURES = 6 + 4 * 2 * 3 + 4 + 7
RESIDUAL_UNIT = 0.02  # of the image width: the reference residual is measured in these (38 px at 1920)
RESIDUAL_CLIP = 10.0  # units: farther residuals all read the same


@dataclass(frozen=True)
class CFDConfig:
    crop_px: int = 48
    sample_points: int = 128
    embedding: int = 128
    width: int = 32
    range_scale_m: float = 60.0

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


class ResidualBlock(nn.Module):
    def __init__(self, inputs: int, outputs: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inputs, outputs, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(outputs)
        self.conv2 = nn.Conv2d(outputs, outputs, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(outputs)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or inputs != outputs:
            self.shortcut = nn.Sequential(
                nn.Conv2d(inputs, outputs, 1, stride, bias=False), nn.BatchNorm2d(outputs)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = torch.relu_(self.bn1(self.conv1(x)))
        return torch.relu_(self.bn2(self.conv2(out)) + self.shortcut(x))


class ImageEncoder(nn.Module):
    """(B, 3, S, S) float crops in [0, 1] -> (B, E) embedding, (B, C) class logits."""

    def __init__(self, config: CFDConfig) -> None:
        super().__init__()
        w = config.width
        self.stem = nn.Sequential(nn.Conv2d(3, w, 3, 2, 1, bias=False), nn.BatchNorm2d(w), nn.ReLU())
        self.blocks = nn.Sequential(
            ResidualBlock(w, w, 1), ResidualBlock(w, 2 * w, 2), ResidualBlock(2 * w, 4 * w, 2)
        )
        self.embed = nn.Linear(4 * w, config.embedding)
        self.classify = nn.Linear(4 * w, NUM_CLASSES)

    def forward(self, crops: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # channels-last input: CPU convolutions run about 2x faster on it, same result
        features = self.blocks(self.stem(crops.contiguous(memory_format=torch.channels_last))).mean(
            dim=(2, 3)
        )
        return self.embed(features), self.classify(features)


def folded_for_inference(encoder: ImageEncoder) -> ImageEncoder:
    """A copy of an eval-mode image encoder with every BatchNorm folded into the convolution before it: the same
    outputs up to float rounding (about 1e-6), and about 1.3x faster on CPU."""
    import copy

    from torch.nn.utils.fusion import fuse_conv_bn_eval

    folded = copy.deepcopy(encoder).eval()
    stem_conv, stem_norm = folded.stem[0], folded.stem[1]
    assert isinstance(stem_conv, nn.Conv2d) and isinstance(stem_norm, nn.BatchNorm2d)
    folded.stem[0], folded.stem[1] = fuse_conv_bn_eval(stem_conv, stem_norm), nn.Identity()
    for block in folded.blocks:
        assert isinstance(block, ResidualBlock)
        block.conv1, block.bn1 = fuse_conv_bn_eval(block.conv1, block.bn1), nn.Identity()  # type: ignore[assignment]
        block.conv2, block.bn2 = fuse_conv_bn_eval(block.conv2, block.bn2), nn.Identity()  # type: ignore[assignment]
        if isinstance(block.shortcut, nn.Sequential):
            conv, norm = block.shortcut[0], block.shortcut[1]
            assert isinstance(conv, nn.Conv2d) and isinstance(norm, nn.BatchNorm2d)
            block.shortcut = nn.Sequential(fuse_conv_bn_eval(conv, norm))
    return folded


def farthest_point_sample(xyz: torch.Tensor, count: int) -> torch.Tensor:
    """(B, N, 3) -> (B, count) indices of farthest point sampling (deterministic start at index 0)."""
    batch, points, _ = xyz.shape
    chosen = torch.zeros(batch, count, dtype=torch.long, device=xyz.device)
    distance = torch.full((batch, points), float("inf"), device=xyz.device)
    farthest = torch.zeros(batch, dtype=torch.long, device=xyz.device)
    rows = torch.arange(batch, device=xyz.device)
    for step in range(count):
        chosen[:, step] = farthest
        center = xyz[rows, farthest].unsqueeze(1)
        distance = torch.minimum(distance, ((xyz - center) ** 2).sum(-1))
        farthest = distance.argmax(-1)
    return chosen


def ball_query(xyz: torch.Tensor, centers: torch.Tensor, radius: float, neighbours: int) -> torch.Tensor:
    """(B, N, 3), (B, M, 3) -> (B, M, K) indices of up to K points within `radius` (padded with the nearest)."""
    distance = torch.cdist(centers, xyz)
    nearest_distance, order = distance.topk(min(neighbours, xyz.shape[1]), dim=-1, largest=False)
    nearest = order[:, :, :1].expand_as(order)
    within = nearest_distance <= radius
    return torch.where(within, order, nearest)


def gather(points: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """points (B, N, C), index (B, M, ...) -> (B, M, ..., C)."""
    batch = points.shape[0]
    flat = index.reshape(batch, -1)
    out = torch.gather(points, 1, flat.unsqueeze(-1).expand(-1, -1, points.shape[-1]))
    return out.reshape(*index.shape, points.shape[-1])


class SetAbstraction(nn.Module):
    def __init__(self, centers: int, radius: float, neighbours: int, inputs: int, outputs: int) -> None:
        super().__init__()
        self.centers, self.radius, self.neighbours = centers, radius, neighbours
        self.mlp = nn.Sequential(
            nn.Linear(inputs + 3, outputs),
            nn.ReLU(inplace=True),
            nn.Linear(outputs, outputs),
            nn.ReLU(inplace=True),
        )

    def forward(self, xyz: torch.Tensor, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        center_index = farthest_point_sample(xyz, self.centers)
        center_xyz = gather(xyz, center_index)
        group = ball_query(xyz, center_xyz, self.radius, self.neighbours)
        local = gather(xyz, group) - center_xyz.unsqueeze(2)
        grouped = torch.cat([local / self.radius, gather(features, group)], dim=-1)
        return center_xyz, self.mlp(grouped).max(dim=2).values


class PointEncoder(nn.Module):
    """(B, P, 4) x, y, z [m] relative to the cluster center, intensity/100 -> (B, E), (B, C)."""

    def __init__(self, config: CFDConfig) -> None:
        super().__init__()
        self.level1 = SetAbstraction(32, 0.8, 16, 1, 64)
        self.level2 = SetAbstraction(8, 2.5, 8, 64, 128)
        self.global_mlp = nn.Sequential(nn.Linear(128 + 3, 128), nn.ReLU())
        self.embed = nn.Linear(128, config.embedding)
        self.classify = nn.Linear(128, NUM_CLASSES)

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        xyz, features = points[..., :3], points[..., 3:4]
        xyz, features = self.level1(xyz, features)
        xyz, features = self.level2(xyz, features)
        pooled = self.global_mlp(torch.cat([xyz / 5.0, features], dim=-1)).max(dim=1).values
        return self.embed(pooled), self.classify(pooled)


class CommonFeatureDiscriminator(nn.Module):
    reference_homography: torch.Tensor  # (3, 3) float64 buffer
    has_reference: torch.Tensor  # () float64 buffer, 1.0 when reference_homography is set

    def __init__(self, config: CFDConfig) -> None:
        super().__init__()
        self.config = config
        self.image = ImageEncoder(config)
        self.points = PointEncoder(config)
        inputs = POSITION_FEATURES + 2 * config.embedding + 2 * NUM_CLASSES
        self.head = nn.Sequential(
            nn.Linear(inputs, 128), nn.ReLU(), nn.Linear(128, 64), nn.ReLU(), nn.Linear(64, 1)
        )
        # reference homography LiDAR ground (x, y, 1) -> pixels, and whether there is one (saved with the weights)
        self.register_buffer("reference_homography", torch.eye(3, dtype=torch.float64))
        self.register_buffer("has_reference", torch.zeros((), dtype=torch.float64))

    def set_reference(self, H: np.ndarray | None) -> None:
        """Use H (3x3, LiDAR ground -> pixels) for the residual position features; None: no reference."""
        with torch.no_grad():
            self.reference_homography.copy_(
                torch.as_tensor(np.eye(3) if H is None else H, dtype=torch.float64)
            )
            self.has_reference.fill_(0.0 if H is None else 1.0)

    def position(
        self,
        uv: torch.Tensor,
        xy: torch.Tensor,
        image_size: tuple[int, int],
        boxes: torch.Tensor | None = None,
        shapes: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(P, POSITION_FEATURES) features of P pairs: camera centers (P, 2) px, LiDAR centers (P, 2) m,
        optionally camera boxes (P, 4) px and LiDAR shapes (P, 4) sx, sy, sz [m], points."""
        return position_features(
            uv,
            xy,
            image_size,
            self.config.range_scale_m,
            self.reference_homography,
            self.has_reference,
            boxes,
            shapes,
        )

    def encode_images(self, crops: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.image(crops)

    def encode_points(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.points(points)

    def pair_logits(
        self,
        position: torch.Tensor,
        z_lidar: torch.Tensor,
        z_camera: torch.Tensor,
        c_lidar: torch.Tensor,
        c_camera: torch.Tensor,
    ) -> torch.Tensor:
        """(P,) same/differ logits for P pairs given their features."""
        features = torch.cat(
            [
                position,
                nn.functional.normalize(z_lidar, dim=-1),
                nn.functional.normalize(z_camera, dim=-1),
                c_lidar.softmax(-1),
                c_camera.softmax(-1),
            ],
            dim=-1,
        )
        return self.head(features).squeeze(-1)


def position_features(
    uv: torch.Tensor,
    xy: torch.Tensor,
    image_size: tuple[int, int],
    range_scale: float,
    reference_homography: torch.Tensor | None = None,
    has_reference: torch.Tensor | None = None,
    boxes: torch.Tensor | None = None,
    shapes: torch.Tensor | None = None,
) -> torch.Tensor:
    """(P, POSITION_FEATURES) pair features:
    - normalized camera center, LiDAR center, their difference delta_p, and Fourier features (sin, cos
      at 3 frequencies) of both centers (30);
    - the residual to the reference homography: (u, v) minus H (x, y) in units of RESIDUAL_UNIT x width,
      clipped (2), its closeness exp(-|r|^2 / 2) and the has-reference flag (4; zero without a reference);
    - sizes: box width and height / image width, LiDAR extent sx / 10 m, sy / 10 m, sz / 5 m,
      log(1 + points) / 6, and the residual in box heights (clipped at 5, / 5) (7; zero where unknown),
      so that the FFN can allow the larger center offsets of large or partly seen objects.
    """
    camera = torch.stack([uv[:, 0] / image_size[0], uv[:, 1] / image_size[1]], dim=-1) * 2 - 1
    lidar = xy / range_scale
    centers = torch.cat([camera, lidar], dim=-1)
    waves = [torch.sin(centers * (np.pi * 2**k)) for k in range(3)] + [
        torch.cos(centers * (np.pi * 2**k)) for k in range(3)
    ]
    residual = torch.zeros((len(uv), 4), dtype=uv.dtype, device=uv.device)
    sizes = torch.zeros((len(uv), 7), dtype=uv.dtype, device=uv.device)
    offset_px: torch.Tensor | None = None
    if reference_homography is not None and has_reference is not None and float(has_reference) > 0:
        ground = torch.cat([xy.double(), torch.ones((len(xy), 1), dtype=torch.float64, device=xy.device)], 1)
        projected = ground @ reference_homography.T
        depth = projected[:, 2:3]
        in_front = depth > 1e-9
        pixels = projected[:, :2] / torch.where(in_front, depth, torch.ones_like(depth))
        unit = RESIDUAL_UNIT * image_size[0]
        offset = torch.where(in_front, (uv.double() - pixels) / unit, torch.full_like(pixels, RESIDUAL_CLIP))
        offset = offset.clamp(-RESIDUAL_CLIP, RESIDUAL_CLIP)
        offset_px = offset.norm(dim=-1) * unit
        residual[:, :2] = (offset / RESIDUAL_CLIP).to(uv.dtype)
        residual[:, 2] = torch.exp(-0.5 * (offset**2).sum(-1)).to(uv.dtype)
        residual[:, 3] = 1.0
    if boxes is not None and len(boxes) == len(uv):
        width = (boxes[:, 2] - boxes[:, 0]).clamp(min=0)
        height = (boxes[:, 3] - boxes[:, 1]).clamp(min=0)
        sizes[:, 0] = width / image_size[0]
        sizes[:, 1] = height / image_size[0]
        if offset_px is not None:
            in_heights = offset_px / height.double().clamp(min=0.01 * image_size[0])
            sizes[:, 6] = (in_heights.clamp(max=5.0) / 5.0).to(uv.dtype)
    if shapes is not None and len(shapes) == len(uv):
        sizes[:, 2] = shapes[:, 0] / 10.0
        sizes[:, 3] = shapes[:, 1] / 10.0
        sizes[:, 4] = shapes[:, 2] / 5.0
        sizes[:, 5] = torch.log1p(shapes[:, 3].clamp(min=0)) / 6.0
    return torch.cat([camera, lidar, camera - lidar, *waves, residual, sizes], dim=-1)
