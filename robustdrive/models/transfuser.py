"""TransFuser (cvpr2021) and TransFuser+ (PAMI 2022): multi-scale transformer fusion of camera and
LiDAR (models.md §2.2-2.5).

After each of the four encoder stages both feature maps are average-pooled to anchor grids, their
tokens concatenated (plus a learned positional embedding and, for TransFuser, a velocity
embedding), passed through pre-LN GPT blocks, split, upsampled bilinearly and added back to both
branches. After the last stage the pooled camera and LiDAR vectors are summed, an MLP gives the
64-d state of the GRU waypoint decoder (goal as ``x + target`` for TransFuser, concatenated for
TransFuser+). TransFuser+ adds auxiliary heads: camera depth and semantics (decoders on the
fused camera map), BEV semantics and CenterNet vehicle detection (on a small FPN over the LiDAR
branch), with TransFuser+'s loss weights [wp 1, bev 1, depth 1, semantics 1, heatmap/size/
offset/yaw-class/yaw-residual 0.2 each]; its weight-0 velocity and brake heads are left out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from robustdrive.config import with_overrides
from robustdrive.models import losses as L
from robustdrive.models._registry import register_model
from robustdrive.models.controllers import PIDConfig, PIDController
from robustdrive.models.encoders import make_encoder
from robustdrive.models.heads import MLP, ConvHead, DenseDecoder, GRUWaypointDecoder
from robustdrive.models.policy import DrivingPolicy, preset_config
from robustdrive.sim.sensors import SensorConfig

N_SEG_CLASSES = 4  # drivable, non-drivable, objects, other
N_YAW_BINS = 12  # CenterNet yaw classes


@dataclass(frozen=True)
class TransFuserConfig:
    """TransFuser / TransFuser+; the defaults are TransFuser's ``cpu`` preset."""

    image_encoder: str = "lite"  # "lite" or "resnet34"
    lidar_encoder: str = "lite"  # "lite" or "resnet18"
    lite_widths: tuple[int, int, int, int] = (16, 32, 64, 128)  # ResNet-lite stage widths
    n_layer: int = 1  # GPT blocks per scale (TransFuser 8, TransFuser+ 4)
    n_head: int = 4  # attention heads
    block_exp: int = 4  # MLP expansion of a GPT block
    dropout: float = 0.0  # embedding, attention and residual dropout (paper 0.1; off in the cpu preset, where it costs ~15% of a step)
    image_anchors: tuple[int, int] = (4, 10)  # camera token grid per scale (TransFuser 8 x 8, TransFuser+ 5 x 22)
    lidar_anchors: tuple[int, int] = (4, 4)  # LiDAR token grid per scale (8 x 8)
    use_velocity: bool = True  # velocity embedding added to every token (TransFuser+ trains without)
    join_dims: tuple[int, ...] = (128, 64)  # MLP after the summed pooled features; last = GRU hidden (512 -> 256, 128, 64)
    goal: str = "sum"  # GRU input: "sum" x + target (TransFuser) or "concat" (TransFuser+)
    aux: bool = False  # TransFuser+'s auxiliary heads
    aux_channels: int = 32  # width of the auxiliary decoders and the LiDAR FPN
    aux_downsample: int = 4  # dense auxiliary outputs at sensor size / this (paper 1)
    max_depth_m: float = 50.0  # depth targets are clipped here and divided by it
    w_bev: float = 1.0  # TransFuser+ loss weights
    w_depth: float = 1.0
    w_semantic: float = 1.0
    w_detection: float = 0.2  # each of heatmap, size, offset, yaw class, yaw residual
    bev_class_weights: tuple[float, ...] = (1.0, 1.0, 3.0, 1.0)  # objects x3 (TransFuser+ [1, 1, 3])
    detect_classes: tuple[int, ...] = (0,)  # box classes detected (TransFuser+: vehicles)
    controller: PIDConfig = field(default_factory=PIDConfig.transfuser)
    # training recipe against inertia (read by robustdrive.training.trainer; driving always sees the true speed):
    speed_dropout: float = 0.0  # P(a training sample's speed input is replaced by 0 m/s); transfuser: 0.5
    pullaway_repeat: int = 1  # visits per epoch of the frames where the expert pulls away from standstill; transfuser: 4


PAPER_TF = {"image_encoder": "resnet34", "lidar_encoder": "resnet18", "n_layer": 8, "image_anchors": (8, 8), "lidar_anchors": (8, 8),
            "dropout": 0.1, "join_dims": (256, 128, 64), "aux_channels": 64, "aux_downsample": 1}
PAPER_TF_PLUS = {**PAPER_TF, "n_layer": 4, "image_anchors": (5, 22)}
PAPER_SENSORS_TF = SensorConfig(camera_height_px=256, camera_width_px=256, camera_fov_deg=75.0, bev_height_px=256, bev_width_px=256)
# TransFuser: a 256 x 256 centre crop of a 400 x 300, 100-degree camera (about 75 degrees wide)
PAPER_SENSORS_TF_PLUS = SensorConfig(camera_height_px=160, camera_width_px=704, camera_fov_deg=120.0, bev_height_px=256, bev_width_px=256)
# TransFuser+: the 160 x 704 crop of its stitched 3-camera view, here one wide camera


class GPTBlock(nn.Module):
    """Pre-LN transformer block: self-attention and a ReLU MLP, each with a residual."""

    def __init__(self, dim: int, n_head: int, block_exp: int, dropout: float):
        super().__init__()
        self.n_head = n_head
        self.ln1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.ln2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, block_exp * dim), nn.ReLU(inplace=True), nn.Linear(block_exp * dim, dim), nn.Dropout(dropout))
        self.attn_drop = dropout
        self.resid_drop = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        b, t, c = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, t, 3, self.n_head, c // self.n_head).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.attn_drop if self.training else 0.0)
        x = x + self.resid_drop(self.proj(y.transpose(1, 2).reshape(b, t, c)))
        return x + self.mlp(self.ln2(x))


class GPTFusion(nn.Module):
    """One scale of TransFuser fusion: anchor tokens of both branches through GPT blocks, added back."""

    def __init__(self, dim: int, image_anchors: tuple[int, int], lidar_anchors: tuple[int, int], cfg: TransFuserConfig):
        super().__init__()
        self.image_anchors, self.lidar_anchors = image_anchors, lidar_anchors
        n_tokens = image_anchors[0] * image_anchors[1] + lidar_anchors[0] * lidar_anchors[1]
        self.pos = nn.Parameter(torch.zeros(1, n_tokens, dim))
        self.vel = nn.Linear(1, dim) if cfg.use_velocity else None
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.Sequential(*[GPTBlock(dim, cfg.n_head, cfg.block_exp, cfg.dropout) for _ in range(cfg.n_layer)])
        self.ln = nn.LayerNorm(dim)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0.0, 0.02)
                nn.init.zeros_(m.bias)

    def forward(self, img: Tensor, lidar: Tensor, speed: Tensor) -> tuple[Tensor, Tensor]:
        b, c = img.shape[:2]
        ti = F.adaptive_avg_pool2d(img, self.image_anchors).flatten(2).transpose(1, 2)
        tl = F.adaptive_avg_pool2d(lidar, self.lidar_anchors).flatten(2).transpose(1, 2)
        x = torch.cat([ti, tl], dim=1) + self.pos
        if self.vel is not None:
            x = x + self.vel(speed[:, None])[:, None]
        x = self.ln(self.blocks(self.drop(x)))
        n_img = ti.shape[1]
        oi = x[:, :n_img].transpose(1, 2).reshape(b, c, *self.image_anchors)
        ol = x[:, n_img:].transpose(1, 2).reshape(b, c, *self.lidar_anchors)
        img = img + F.interpolate(oi, size=img.shape[-2:], mode="bilinear", align_corners=False)
        lidar = lidar + F.interpolate(ol, size=lidar.shape[-2:], mode="bilinear", align_corners=False)
        return img, lidar


class LidarFPN(nn.Module):
    """Top-down feature pyramid over LiDAR stages 2-4, output at stage 2's resolution."""

    def __init__(self, channels: list[int], dim: int):
        super().__init__()
        self.lateral = nn.ModuleList(nn.Conv2d(c, dim, 1) for c in channels[1:])
        self.smooth = nn.Sequential(nn.Conv2d(dim, dim, 3, 1, 1), nn.ReLU(inplace=True))

    def forward(self, feats: list[Tensor]) -> Tensor:
        p = self.lateral[-1](feats[-1])
        for lat, f in zip(reversed(self.lateral[:-1]), reversed(feats[1:-1])):
            p = lat(f) + F.interpolate(p, size=f.shape[-2:], mode="bilinear", align_corners=False)
        return self.smooth(p)


class TransFuser(DrivingPolicy):
    """TransFuser (``aux=False``) or TransFuser+ (``aux=True``)."""

    family = "transfuser"

    def __init__(self, name: str, cfg: TransFuserConfig, sensors: SensorConfig, preset: str, original_frame: str = "tf21"):
        super().__init__(name, sensors, preset, cfg)
        self.original_frame = original_frame
        self.image = make_encoder(cfg.image_encoder, 3, cfg.lite_widths)
        self.lidar = make_encoder(cfg.lidar_encoder, 2, cfg.lite_widths)
        if self.image.channels != self.lidar.channels:
            raise ValueError(f"camera and LiDAR stage widths differ: {self.image.channels} vs {self.lidar.channels}")
        self.fusion = nn.ModuleList(GPTFusion(c, cfg.image_anchors, cfg.lidar_anchors, cfg) for c in self.image.channels)
        c4 = self.image.out_channels
        self.join = MLP([c4, *cfg.join_dims], last_act=True)
        self.decoder = GRUWaypointDecoder(cfg.join_dims[-1], 4, goal=cfg.goal)
        if cfg.aux:
            ds, a = cfg.aux_downsample, cfg.aux_channels
            self.front_size = (sensors.camera_height_px // ds, sensors.camera_width_px // ds)
            self.bev_size = (sensors.bev_height_px // ds, sensors.bev_width_px // ds)
            up_img = _doublings(self.image.stride, ds)
            self.depth_head = DenseDecoder(c4, a, 1, self.front_size, n_up=up_img)
            self.semantic_head = DenseDecoder(c4, a, N_SEG_CLASSES, self.front_size, n_up=up_img)
            self.fpn = LidarFPN(self.lidar.channels, a)
            self.bev_head = DenseDecoder(a, a, N_SEG_CLASSES, self.bev_size, n_up=_doublings(self.lidar.stride // 4, ds))
            self.det_heads = nn.ModuleDict({"heatmap": ConvHead(a, a, 1, bias_init=-2.19), "size": ConvHead(a, a, 2),
                                            "offset": ConvHead(a, a, 2), "yaw_class": ConvHead(a, a, N_YAW_BINS), "yaw_res": ConvHead(a, a, 1)})
            self.register_buffer("bev_w", torch.tensor(cfg.bev_class_weights), persistent=False)

    def forward(self, feats: Mapping[str, Tensor], aux: bool = True) -> dict[str, Tensor]:
        cfg = self.config
        speed = feats["speed"]
        x, y = self.image.stem_forward(self.normalize_rgb(feats["rgb"])), self.lidar.stem_forward(feats["lidar_bev"])
        lidar_feats = []
        for stage_i, stage_l, fuse in zip(self.image.stages, self.lidar.stages, self.fusion):
            x, y = fuse(stage_i(x), stage_l(y), speed)
            lidar_feats.append(y)
        fused = x.mean(dim=(2, 3)) + y.mean(dim=(2, 3))
        out = {"waypoints": self.decoder(self.join(fused), feats["target_point"])}
        if cfg.aux and aux:
            out["depth"] = torch.sigmoid(self.depth_head(x))[:, 0]
            out["seg_front"] = self.semantic_head(x)
            p2 = self.fpn(lidar_feats)
            out["seg_bev"] = self.bev_head(p2)
            out.update({k: head(p2) for k, head in self.det_heads.items()})
        return out

    def loss(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        cfg = self.config
        terms = {"wp": L.waypoint_l1(out["waypoints"], batch["waypoints"].float())}
        if cfg.aux:
            depth = L.resize_dense(batch["depth_front"].float(), self.front_size).clamp(0, cfg.max_depth_m) / cfg.max_depth_m
            terms["depth"] = cfg.w_depth * (out["depth"] - depth).abs().mean()
            terms["semantic"] = cfg.w_semantic * F.cross_entropy(out["seg_front"], L.resize_labels(batch["seg_front"], self.front_size))
            terms["bev"] = cfg.w_bev * F.cross_entropy(out["seg_bev"], L.resize_labels(batch["seg_bev"], self.bev_size), weight=self.bev_w)
            terms.update(self._detection_loss(out, batch))
        terms["total"] = torch.stack(list(terms.values())).sum()
        return terms

    def _detection_loss(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        cfg = self.config
        heat, idx, reg = centernet_targets(batch["boxes"].float(), batch["boxes_mask"].bool(), tuple(out["heatmap"].shape[-2:]),
                                           self.sensors, cfg.detect_classes)
        w = cfg.w_detection
        terms = {"heatmap": w * L.gaussian_focal_loss(out["heatmap"][:, 0], heat)}
        b, r, c = idx
        if len(b) == 0:
            zero = out["size"].sum() * 0.0
            return {**terms, "size": zero, "offset": zero, "yaw_class": zero, "yaw_res": zero}
        terms["size"] = w * F.l1_loss(out["size"][b, :, r, c], reg["size"])
        terms["offset"] = w * F.l1_loss(out["offset"][b, :, r, c], reg["offset"])
        terms["yaw_class"] = w * F.cross_entropy(out["yaw_class"][b, :, r, c], reg["yaw_bin"])
        terms["yaw_res"] = w * F.smooth_l1_loss(out["yaw_res"][b, 0, r, c], reg["yaw_res"])
        return terms

    def controller(self) -> PIDController:
        return PIDController(self.config.controller, self.sensors, self.control_dt)


def _doublings(stride: int, downsample: int) -> int:
    """x2 upsamplings from a feature map at ``stride`` to outputs at ``downsample`` (at least 0)."""
    return max(0, round(math.log2(stride / downsample)))


def centernet_targets(boxes: Tensor, mask: Tensor, grid: tuple[int, int], sensors: SensorConfig,
                      classes: tuple[int, ...]) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor], dict[str, Tensor]]:
    """CenterNet targets on the BEV grid ``grid`` (rows forward-far first, columns left first, as
    ``lidar_bev``): the Gaussian heatmap (B, Hp, Wp) (1 at each box's centre cell, sigma from its
    size), the (batch, row, col) indices of the valid boxes and their regression targets (size m,
    sub-cell offset, yaw bin and residual rad)."""
    hp, wp = grid
    cell_x, cell_y = sensors.bev_forward_m / hp, 2 * sensors.bev_lateral_m / wp
    cls, x, y, yaw, length, width = boxes[..., 0], boxes[..., 1], boxes[..., 2], boxes[..., 3], boxes[..., 4], boxes[..., 5]
    u = (sensors.bev_forward_m - x) / cell_x - 0.5
    v = (sensors.bev_lateral_m - y) / cell_y - 0.5
    ri, ci = u.round(), v.round()
    keep = mask & torch.isin(cls.long(), torch.tensor(classes, device=boxes.device)) & (ri >= 0) & (ri < hp) & (ci >= 0) & (ci < wp)
    sigma = (torch.hypot(length / cell_x, width / cell_y) / 6).clamp_min(0.5)
    rows = torch.arange(hp, device=boxes.device, dtype=boxes.dtype)
    cols = torch.arange(wp, device=boxes.device, dtype=boxes.dtype)
    d2 = (rows[None, None, :, None] - ri[..., None, None]) ** 2 + (cols[None, None, None, :] - ci[..., None, None]) ** 2
    g = torch.exp(-d2 / (2 * sigma[..., None, None] ** 2)) * keep[..., None, None]
    heat = g.amax(dim=1) if boxes.shape[1] else boxes.new_zeros(boxes.shape[0], hp, wp)
    b, n = torch.nonzero(keep, as_tuple=True)
    bin_w = 2 * math.pi / N_YAW_BINS
    yaw_k = torch.remainder(yaw[b, n] + math.pi, 2 * math.pi)
    yaw_bin = (yaw_k / bin_w).floor().long().clamp(0, N_YAW_BINS - 1)
    reg = {"size": torch.stack([length[b, n], width[b, n]], dim=1),
           "offset": torch.stack([u[b, n] - ri[b, n], v[b, n] - ci[b, n]], dim=1),
           "yaw_bin": yaw_bin, "yaw_res": yaw_k - (yaw_bin.to(yaw_k.dtype) + 0.5) * bin_w}
    return heat, (b, ri[b, n].long(), ci[b, n].long()), reg


def _build(name: str, preset: str, sensors: SensorConfig | Mapping[str, Any] | None, base: dict[str, Any], paper: dict[str, Any],
           paper_sensors: SensorConfig, overrides: dict[str, Any], original_frame: str) -> TransFuser:
    cfg, sensors = preset_config(with_overrides(TransFuserConfig(), base), preset, paper, overrides, sensors, paper_sensors)
    return TransFuser(name, cfg, sensors, preset, original_frame)


@register_model
def transfuser(preset: str = "cpu", sensors: SensorConfig | Mapping[str, Any] | None = None, **overrides: Any) -> TransFuser:
    """TransFuser (cvpr2021): GPT fusion at four scales, summed features, GRU with x + target, TF21 PID;
    trained with speed dropout 0.5 and the pull-away frames repeated 4x (its velocity embedding
    otherwise teaches it to stay at standstill: inertia)."""
    base = {"speed_dropout": 0.5, "pullaway_repeat": 4}
    return _build("transfuser", preset, sensors, base, PAPER_TF, PAPER_SENSORS_TF, overrides, "tf21")


@register_model
def transfuser_plus(preset: str = "cpu", sensors: SensorConfig | Mapping[str, Any] | None = None, **overrides: Any) -> TransFuser:
    """TransFuser+ (2022): TransFuser with depth, semantics, BEV and detection heads, no velocity
    input, GRU on concat(x, target), TransFuser+'s PID and creep."""
    base = {"aux": True, "use_velocity": False, "goal": "concat", "controller": PIDConfig.transfuser_plus()}
    return _build("transfuser_plus", preset, sensors, base, PAPER_TF_PLUS, PAPER_SENSORS_TF_PLUS, overrides, "tf22")
