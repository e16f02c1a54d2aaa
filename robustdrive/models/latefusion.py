"""LateFusion: camera and LiDAR encoded separately, pooled, concatenated with the speed and fused
by an MLP (the paper's LateFusion baseline, models.md §2.6); GRU waypoint decoder on
concat(x, target) as TransFuser cvpr2021's ``late_fusion``; L1 to the expert's waypoints.

TransFuser's own LateFusion sums the pooled vectors and uses no speed; ``fusion="sum"`` with
``use_speed=False`` gives that variant.

With the speed input, behaviour cloning learns "standing -> keep standing" (a quarter of the frames
stand, 3% pull away) and the policy never leaves its first red light. The cpu and paper presets
therefore train with ``speed_dropout`` 0.5 (the speed input is 0 m/s in half of the training
samples, so the camera and LiDAR have to tell when to go) and ``pullaway_repeat`` 4 (the
pull-away frames four times an epoch); see robustdrive.training.trainer.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from robustdrive.models import losses as L
from robustdrive.models._registry import register_model
from robustdrive.models.controllers import PIDConfig, PIDController
from robustdrive.models.encoders import PooledEncoder, make_encoder
from robustdrive.models.heads import MLP, GRUWaypointDecoder
from robustdrive.models.policy import DrivingPolicy, preset_config
from robustdrive.sim.sensors import SensorConfig


@dataclass(frozen=True)
class LateFusionConfig:
    """LateFusion; the defaults are the ``cpu`` preset."""

    image_encoder: str = "lite"  # "lite" or "resnet34"
    lidar_encoder: str = "lite"  # "lite" or "resnet18"
    lite_widths: tuple[int, int, int, int] = (16, 32, 64, 128)  # ResNet-lite stage widths
    feat_dim: int = 128  # per-modality embedding (paper 512)
    fusion: str = "concat"  # "concat" (the paper's description) or "sum" (TransFuser's code)
    use_speed: bool = True  # append the speed to the fused vector
    join_dims: tuple[int, ...] = (128, 64)  # fusion MLP widths; last = GRU hidden (paper 256, 128, 64)
    controller: PIDConfig = field(default_factory=PIDConfig.latefusion)
    # training recipe against inertia (read by robustdrive.training.trainer; driving always sees the true speed):
    speed_dropout: float = 0.5  # P(a training sample's speed input is replaced by 0 m/s)
    pullaway_repeat: int = 4  # visits per epoch of the frames where the expert pulls away from standstill


PAPER = {"image_encoder": "resnet34", "lidar_encoder": "resnet18", "feat_dim": 512, "join_dims": (256, 128, 64)}
PAPER_SENSORS = SensorConfig(camera_height_px=256, camera_width_px=256, camera_fov_deg=75.0, bev_height_px=256, bev_width_px=256)
# as TransFuser cvpr2021 (its LateFusion baseline shares the inputs)


class LateFusion(DrivingPolicy):
    """Concatenate (or sum) pooled camera and LiDAR embeddings, MLP, GRU waypoints."""

    family = "latefusion"

    def __init__(self, name: str, cfg: LateFusionConfig, sensors: SensorConfig, preset: str):
        super().__init__(name, sensors, preset, cfg)
        if cfg.fusion not in ("concat", "sum"):
            raise ValueError(f"fusion must be 'concat' or 'sum', got {cfg.fusion!r}")
        self.image = PooledEncoder(make_encoder(cfg.image_encoder, 3, cfg.lite_widths), cfg.feat_dim)
        self.lidar = PooledEncoder(make_encoder(cfg.lidar_encoder, 2, cfg.lite_widths), cfg.feat_dim)
        fused = cfg.feat_dim * (2 if cfg.fusion == "concat" else 1) + (1 if cfg.use_speed else 0)
        self.join = MLP([fused, *cfg.join_dims], last_act=True)
        self.decoder = GRUWaypointDecoder(cfg.join_dims[-1], 4, goal="concat")

    def forward(self, feats: Mapping[str, Tensor], aux: bool = True) -> dict[str, Tensor]:
        cfg = self.config
        img = self.image(self.normalize_rgb(feats["rgb"]))
        lid = self.lidar(feats["lidar_bev"])
        x = torch.cat([img, lid], dim=1) if cfg.fusion == "concat" else img + lid
        if cfg.use_speed:
            x = torch.cat([x, feats["speed"][:, None]], dim=1)
        return {"waypoints": self.decoder(self.join(x), feats["target_point"])}

    def loss(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        wp = L.waypoint_l1(out["waypoints"], batch["waypoints"].float())
        return {"wp": wp, "total": wp}

    def controller(self) -> PIDController:
        return PIDController(self.config.controller, self.sensors, self.control_dt)


@register_model
def latefusion(preset: str = "cpu", sensors: SensorConfig | Mapping[str, Any] | None = None, **overrides: Any) -> LateFusion:
    """LateFusion: concat pooled camera + LiDAR features and speed, MLP, GRU; LateFusion's PID."""
    cfg, sensors = preset_config(LateFusionConfig(), preset, PAPER, overrides, sensors, PAPER_SENSORS)
    return LateFusion("latefusion", cfg, sensors, preset)
