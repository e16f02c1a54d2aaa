"""LAV (Chen & Kraehenbuehl, CVPR 2022, "Learning from All Vehicles"), scaled like the other
families (reference/lav_wor.md §1 and §3).

Perception. A camera network predicts the four semantic classes (LAV's ERFNet stage) and, from its
pooled features, the probability that the expert brakes (LAV's brake classifier). The LiDAR is
painted with those semantics as LAV paints its points: our LiDAR is a BEV histogram of two height
bins, so each cell of each bin looks up the camera's class probabilities at the pixel where the
cell's centre, at the bin's height (``paint_heights_m``), projects through the camera of the
policy's SensorConfig (pinhole, mount and pitch as the renderer's), weighted by the bin's return
count; cells outside the image get nothing. A BEV network over [LiDAR, painted semantics] gives a
metric feature map (2 m cells at the ``cpu`` preset, 1 m at ``paper``) with LAV's detection heads (vehicle and
pedestrian centre heatmaps, box size, orientation cos/sin) and a BEV semantic head.

Motion planning, the family's identity. Rotated crops of the feature map, one around the ego and one
around each other vehicle in its own heading frame, go through ONE planner: a crop CNN embedding,
one cast branch per route command (GRU increments, LAV's ``cast``) and a command classifier. The
ego's cast at its command is refined by a GRU fed with the target point (LAV's ``plan``, iterated).
It is trained on the future trajectories of every vehicle in view (the ``box_futures`` labels):
L1 of every plan iteration and of the ego's cast at its command to the ego's future; for each other
vehicle the minimum over the branches of the L1 to its future in its own frame (LAV's
winner-takes-all, since its command is unknown); 0.1 x the BCE of the command classifier (the ego's
command; for another vehicle the winning branch). At test time the detected vehicles are cropped
and forecast by the same heads, and :class:`~robustdrive.models.controllers.LAVController` brakes
on the brake classifier or on a forecast that meets the ego's plan.

Simplifications (documented choices, not LAV's): one training stage: LAV first trains a privileged
planner on ground-truth BEV maps and distils its casts into the sensor model; here the planner is
trained end to end on the sensor model's features against the ground-truth futures the teacher was
trained on, with the other vehicles' crops at their labelled boxes (as LAV's student). Four command
branches (the simulator's commands; LAV has six, with lane changes). One LiDAR sweep (LAV fuses two),
so the other vehicles' speeds are seen only through context. The brake classifier shares the
segmentation network's encoder (LAV trains a separate ResNet-18 with auxiliary segmentation).
The brake label is the expert's plan speed below the controller's brake speed (LAV's: the
expert's brake, or a hazard at the ego).

Waypoint frame of the original: LAV plans in its BEV image frame (x right, forward -y); its PID
flips y and steers by ``90 deg - atan2``, as TransFuser cvpr2021 does, so ``original_frame`` is
``"tf21"`` (the authors' fixed-reference FGSM reads it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from robustdrive.models import losses as L
from robustdrive.models._registry import register_model
from robustdrive.models.contract import N_COMMANDS, N_WAYPOINTS
from robustdrive.models.controllers import LAVController, LAVControllerConfig
from robustdrive.models.encoders import BasicBlock, make_encoder
from robustdrive.models.heads import MLP, ConvHead, DenseDecoder
from robustdrive.models.policy import DrivingPolicy, preset_config
from robustdrive.models.transfuser import N_YAW_BINS, centernet_targets
from robustdrive.sim.sensors import SensorConfig

N_SEG_CLASSES = 4  # drivable, non-drivable, objects, other
VEHICLE, PEDESTRIAN = 0, 1  # box classes with a detection heatmap (channel = class)
BEV_HEADS = {"heatmap": 2, "size": 2, "orientation": 2, "seg_bev": N_SEG_CLASSES}  # outputs on the BEV feature map: channels


@dataclass(frozen=True)
class LAVConfig:
    """LAV-like policy; the defaults are the ``cpu`` preset."""

    camera_encoder: str = "lite"  # camera backbone: "lite" or resnet18/34/50 (LAV: ERFNet + ResNet-18)
    lite_widths: tuple[int, int, int, int] = (8, 32, 64, 128)  # ResNet-lite stage widths
    seg_channels: int = 8  # width of the camera semantics decoder
    seg_downsample: int = 2  # camera semantics at sensor size / this
    paint_heights_m: tuple[float, float] = (0.0, 0.8)  # height looked up in the camera for LiDAR bin 0 and 1, m
    bev_widths: tuple[int, int] = (16, 64)  # BEV network stage widths (the feature map's stride and twice it)
    bev_stride: int = 4  # BEV pixels per feature-map cell, 2 or 4 (4: 2 m cells of the 0.5 m BEV, 16 x 16)
    bev_channels: int = 48  # feature map channels (LAV 192)
    head_channels: int = 16  # width of the shared 3x3 trunk of the detection and BEV semantic heads
    crop_forward_m: float = 20.0  # ROI window ahead of an agent, m (LAV: a 48 m window)
    crop_back_m: float = 4.0  # ... behind it, m
    crop_half_width_m: float = 12.0  # ... to each side, m
    crop_cells: int = 12  # samples per side of a crop
    crop_channels: int = 32  # channels of the crop CNN
    embed_dim: int = 128  # agent embedding (LAV 512)
    cast_hidden: int = 64  # hidden size of each command branch's GRU (LAV 64)
    plan_hidden: int = 128  # hidden size of the refinement GRU (LAV 512)
    plan_iters: int = 2  # refinement iterations (LAV 5)
    other_range_m: float = 15.0  # other vehicles farther than this are not planner labels, m (LAV 15)
    max_detections: int = 8  # detected vehicles forecast at test time (LAV 20)
    det_pool: int = 3  # max-pool window of the peak extraction, cells (LAV 7 px at 4 px/m, here 6 m at 2 m cells)
    det_score: float = 0.2  # detection score threshold (LAV 0.2)
    det_min_range_m: float = 2.0  # peaks closer than this to the ego centre are the ego itself, m
    w_plan: float = 1.0  # loss weights
    w_cast: float = 1.0
    w_other: float = 1.0
    w_command: float = 0.1
    w_detection: float = 1.0  # heatmap, size and orientation each
    w_bev: float = 2.0  # BEV semantics (LAV: 2.0 on its map segmentation)
    w_semantic: float = 1.0  # camera semantics
    w_brake: float = 1.0
    bev_class_weights: tuple[float, ...] = (1.0, 1.0, 3.0, 1.0)  # objects x3, as TransFuser+'s BEV head
    controller: LAVControllerConfig = field(default_factory=LAVControllerConfig)


PAPER = {"camera_encoder": "resnet18", "seg_channels": 64, "seg_downsample": 2, "bev_widths": (64, 128), "bev_stride": 2,
         "bev_channels": 192, "head_channels": 128, "crop_cells": 24, "crop_channels": 64, "embed_dim": 512, "plan_hidden": 512,
         "plan_iters": 5, "max_detections": 20, "det_pool": 7}
PAPER_SENSORS = SensorConfig(camera_height_px=288, camera_width_px=768, camera_fov_deg=120.0, bev_height_px=256, bev_width_px=256)
# LAV: three 256 x 288 front cameras at yaw 0 and +-60 deg stitched (here one 120-degree camera of that size), a BEV at 8 px/m


def paint_grid(sensors: SensorConfig, height_m: float) -> Tensor:
    """(Hb, Wb, 2) ``grid_sample`` coordinates (align_corners=False) of the camera pixel where each
    BEV cell's centre at ``height_m`` over the ground projects; 2.0 (outside) where it is behind the
    camera or off the image. The camera model is the renderer's: pinhole with
    ``fx = (W / 2) / tan(fov / 2)``, mounted ``camera_x_m`` ahead of the ego centre at
    ``camera_z_m``, pitched down by ``camera_pitch_deg``."""
    s = sensors
    hb, wb = s.bev_height_px, s.bev_width_px
    x = s.bev_forward_m - (torch.arange(hb, dtype=torch.float64) + 0.5) * s.bev_forward_m / hb
    y = s.bev_lateral_m - (torch.arange(wb, dtype=torch.float64) + 0.5) * 2 * s.bev_lateral_m / wb
    gx, gy = torch.meshgrid(x, y, indexing="ij")
    rel = torch.stack([gx - s.camera_x_m, gy, torch.full_like(gx, height_m - s.camera_z_m)], dim=-1)
    p = math.radians(s.camera_pitch_deg)
    rot = torch.tensor([[0.0, -1.0, 0.0], [-math.sin(p), 0.0, -math.cos(p)], [math.cos(p), 0.0, -math.sin(p)]], dtype=torch.float64)
    cam = rel @ rot.T  # camera right, down, forward
    fx = (s.camera_width_px / 2) / math.tan(math.radians(s.camera_fov_deg) / 2)
    depth = cam[..., 2].clamp_min(1e-6)
    u = fx * cam[..., 0] / depth + s.camera_width_px / 2
    v = fx * cam[..., 1] / depth + s.camera_height_px / 2
    grid = torch.stack([2 * u / s.camera_width_px - 1, 2 * v / s.camera_height_px - 1], dim=-1)
    seen = (cam[..., 2] > 0.1) & (grid.abs() <= 1).all(dim=-1)
    return torch.where(seen[..., None], grid, torch.full_like(grid, 2.0)).float()


class BEVNet(nn.Module):
    """[LiDAR, painted semantics] -> a feature map at ``stride`` (2 or 4): a stride-2 stem, a block
    (stride ``stride / 2``), a stride-2 block upsampled and concatenated back (LAV's multi-stride
    PointPillars CNN, scaled)."""

    def __init__(self, in_channels: int, widths: tuple[int, int], out_channels: int, stride: int = 2):
        super().__init__()
        if stride not in (2, 4):
            raise ValueError(f"BEV feature stride must be 2 or 4, got {stride}")
        a, b = widths
        self.stem = nn.Sequential(nn.Conv2d(in_channels, a, 3, 2, 1, bias=False), nn.BatchNorm2d(a), nn.ReLU(inplace=True))
        self.block1 = BasicBlock(a, a, stride=stride // 2)
        self.block2 = BasicBlock(a, b, stride=2)
        self.fuse = nn.Sequential(nn.Conv2d(a + b, out_channels, 1, bias=False), nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))

    def forward(self, x: Tensor) -> Tensor:
        x1 = self.block1(self.stem(x))
        x2 = F.interpolate(self.block2(x1), size=x1.shape[-2:], mode="bilinear", align_corners=False)
        return self.fuse(torch.cat([x1, x2], dim=1))


class CastHead(nn.Module):
    """LAV's cast: one GRU branch per command turns an agent embedding into T waypoints (summed
    increments, the agent's own frame), and a command classifier scores the branches."""

    def __init__(self, embed_dim: int, hidden: int, n_branches: int = N_COMMANDS, n_steps: int = N_WAYPOINTS):
        super().__init__()
        self.n_steps = n_steps
        self.init = nn.ModuleList(nn.Linear(embed_dim, hidden) for _ in range(n_branches))
        self.cells = nn.ModuleList(nn.GRUCell(2, hidden) for _ in range(n_branches))
        self.out = nn.ModuleList(nn.Linear(hidden, 2) for _ in range(n_branches))
        self.command = nn.Linear(embed_dim, n_branches)

    def forward(self, e: Tensor) -> tuple[Tensor, Tensor]:
        """``e`` (M, E) -> casts (M, K, T, 2) and command logits (M, K)."""
        casts = []
        for init, cell, out in zip(self.init, self.cells, self.out):
            h, x, steps = torch.tanh(init(e)), e.new_zeros(e.shape[0], 2), []
            for _ in range(self.n_steps):
                h = cell(x, h)
                x = x + out(h)
                steps.append(x)
            casts.append(torch.stack(steps, dim=1))
        return torch.stack(casts, dim=1), self.command(e)


class PlanHead(nn.Module):
    """LAV's plan: a GRU with inputs [target point, cast waypoint] outputs a residual on the cast;
    the result is fed back as the next iteration's cast."""

    def __init__(self, embed_dim: int, hidden: int):
        super().__init__()
        self.init = nn.Linear(embed_dim, hidden)
        self.cell = nn.GRUCell(4, hidden)
        self.out = nn.Linear(hidden, 2)

    def forward(self, e: Tensor, cast: Tensor, target: Tensor, iters: int) -> list[Tensor]:
        """``e`` (B, E), ``cast`` (B, T, 2), ``target`` (B, 2) -> the plan (B, T, 2) of every iteration."""
        plans = []
        for _ in range(iters):
            h, steps = torch.tanh(self.init(e)), []
            for t in range(cast.shape[1]):
                h = self.cell(torch.cat([target, cast[:, t]], dim=1), h)
                steps.append(cast[:, t] + self.out(h))
            cast = torch.stack(steps, dim=1)
            plans.append(cast)
        return plans


def rotate(xy: Tensor, yaw: Tensor) -> Tensor:
    """Points ``xy`` (..., T, 2) of frames turned by ``yaw`` (...,) counter-clockwise."""
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], dim=-1)


class LAV(DrivingPolicy):
    """LAV-like policy (see the module docstring)."""

    family = "lav"
    original_frame = "tf21"

    def __init__(self, name: str, cfg: LAVConfig, sensors: SensorConfig, preset: str):
        super().__init__(name, sensors, preset, cfg)
        self.camera = make_encoder(cfg.camera_encoder, 3, cfg.lite_widths)
        ds = cfg.seg_downsample
        self.seg_size = (sensors.camera_height_px // ds, sensors.camera_width_px // ds)
        stage3_stride = self.camera.stride // 2
        self.seg_head = DenseDecoder(self.camera.channels[2], cfg.seg_channels, N_SEG_CLASSES, self.seg_size,
                                     n_up=max(0, round(math.log2(stage3_stride / ds))))
        self.brake_head = MLP([self.camera.out_channels, 64, 1])
        self.register_buffer("paint", torch.stack([paint_grid(sensors, h) for h in cfg.paint_heights_m]), persistent=False)
        self.bev = BEVNet(2 + 2 * N_SEG_CLASSES, cfg.bev_widths, cfg.bev_channels, cfg.bev_stride)
        c = cfg.bev_channels
        self.bev_heads = ConvHead(c, cfg.head_channels, sum(BEV_HEADS.values()))  # one 3x3 trunk, a 1x1 per output
        with torch.no_grad():
            self.bev_heads[-1].bias[: BEV_HEADS["heatmap"]] = -2.19  # CenterNet's prior of 0.1 on the heatmaps
        self.register_buffer("bev_w", torch.tensor(cfg.bev_class_weights), persistent=False)
        n = cfg.crop_cells
        a = torch.linspace(cfg.crop_forward_m, -cfg.crop_back_m, n + 1)
        b = torch.linspace(cfg.crop_half_width_m, -cfg.crop_half_width_m, n + 1)
        a, b = 0.5 * (a[1:] + a[:-1]), 0.5 * (b[1:] + b[:-1])  # cell centres, forward-far and left first like the BEV
        self.register_buffer("crop_local", torch.stack(torch.meshgrid(a, b, indexing="ij"), dim=-1), persistent=False)
        k = cfg.crop_channels
        side = math.ceil(math.ceil(n / 2) / 2)
        self.crop_reduce = nn.Conv2d(c, k, 1)  # on the whole map, before cropping (cheaper than on every crop)
        self.crop_net = nn.Sequential(nn.ReLU(), nn.Conv2d(k, k, 3, 2, 1), nn.ReLU(inplace=True), nn.Conv2d(k, k, 3, 2, 1), nn.ReLU(inplace=True),
                                      nn.Flatten(), nn.Linear(k * side * side, cfg.embed_dim), nn.ReLU(inplace=True))
        self.cast = CastHead(cfg.embed_dim, cfg.cast_hidden)
        self.plan_head = PlanHead(cfg.embed_dim, cfg.plan_hidden)

    # ------------------------------------------------------------------ perception
    def painted_lidar(self, seg_logits: Tensor, lidar: Tensor) -> Tensor:
        """(B, 2 + 2 x 4, Hb, Wb): the LiDAR bins and, per bin, the camera's class probabilities at
        the cells' projections times the bin's returns (differentiable in the camera)."""
        probs = torch.softmax(seg_logits, dim=1)
        b = probs.shape[0]
        painted = [F.grid_sample(probs, self.paint[h].expand(b, -1, -1, -1), align_corners=False) * lidar[:, h:h + 1]
                   for h in range(self.paint.shape[0])]
        return torch.cat([lidar, *painted], dim=1)

    def crops(self, bev: Tensor, xy: Tensor, yaw: Tensor) -> Tensor:
        """Rotated ROI crops of the feature map ``bev`` (B, C, Hf, Wf) around agents at ``xy``
        (B, N, 2) heading ``yaw`` (B, N), ego frame: (B * N, C, S, S); zeros outside the map."""
        s = self.sensors
        b, n = yaw.shape
        pts = xy[:, :, None, None] + rotate(self.crop_local.expand(b, n, -1, -1, -1), yaw[:, :, None])
        grid = torch.stack([-pts[..., 1] / s.bev_lateral_m, 1 - 2 * pts[..., 0] / s.bev_forward_m], dim=-1)
        cs = self.config.crop_cells
        out = F.grid_sample(bev, grid.reshape(b, n * cs, cs, 2), align_corners=False)
        c = bev.shape[1]
        return out.view(b, c, n, cs, cs).transpose(1, 2).reshape(b * n, c, cs, cs)

    def cast_agents(self, crop_map: Tensor, xy: Tensor, yaw: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The shared planner on agents at ``xy`` (B, N, 2), ``yaw`` (B, N) of ``crop_map`` (the
        ``crop_features`` output: the feature map through ``crop_reduce``, computed once for the ego
        and every other agent): embeddings (B, N, E), casts in each agent's own frame (B, N, K, T, 2)
        and command logits (B, N, K)."""
        b, n = yaw.shape
        e = self.crop_net(self.crops(crop_map, xy, yaw))
        casts, logits = self.cast(e)
        return e.view(b, n, e.shape[-1]), casts.view(b, n, *casts.shape[1:]), logits.view(b, n, logits.shape[-1])

    def detect(self, heatmap: Tensor, orientation: Tensor) -> Tensor:
        """Vehicle peaks of ``heatmap`` (B, 2, Hf, Wf) logits: (B, N, 4) rows ``(score, x, y, yaw)``,
        ego frame; score 0 where fewer than N peaks pass ``det_score`` (LAV's extract_peak)."""
        cfg, s = self.config, self.sensors
        heat = torch.sigmoid(heatmap[:, VEHICLE])
        b, hf, wf = heat.shape
        peaks = heat * (F.max_pool2d(heat[:, None], cfg.det_pool, 1, cfg.det_pool // 2)[:, 0] == heat)
        score, idx = peaks.flatten(1).topk(min(cfg.max_detections, hf * wf), dim=1)
        rows, cols = idx // wf, idx % wf
        x = s.bev_forward_m - (rows + 0.5) * s.bev_forward_m / hf
        y = s.bev_lateral_m - (cols + 0.5) * 2 * s.bev_lateral_m / wf
        ori = orientation.flatten(2).gather(2, idx[:, None].expand(-1, 2, -1))
        keep = (score > cfg.det_score) & (torch.hypot(x, y) >= cfg.det_min_range_m)
        return torch.stack([score * keep, x, y, torch.atan2(ori[:, 1], ori[:, 0])], dim=-1)

    # ------------------------------------------------------------------ policy
    def forward(self, feats: Mapping[str, Tensor], aux: bool = True) -> dict[str, Tensor]:
        cfg = self.config
        cam = self.camera(self.normalize_rgb(feats["rgb"]))
        seg = self.seg_head(cam[2])
        p_brake = torch.sigmoid(self.brake_head(cam[3].mean(dim=(2, 3)))[:, 0])
        bev = self.bev(self.painted_lidar(seg, feats["lidar_bev"]))
        maps = dict(zip(BEV_HEADS, self.bev_heads(bev).split(list(BEV_HEADS.values()), dim=1)))
        heatmap, orientation = maps["heatmap"], maps["orientation"]
        b = bev.shape[0]
        zero = bev.new_zeros(b, 1)
        crop_map = self.crop_reduce(bev)
        ego_e, ego_cast, ego_logits = self.cast_agents(crop_map, bev.new_zeros(b, 1, 2), zero)
        command = feats["command"].float()
        cast_at_command = (ego_cast[:, 0] * command[:, :, None, None]).sum(dim=1)
        plans = self.plan_head(ego_e[:, 0], cast_at_command, feats["target_point"].float(), cfg.plan_iters)
        out = {"waypoints": plans[-1], "p_brake": p_brake}
        if not self.training:  # the controller's forecasts of the detected vehicles (training crops the labelled boxes)
            det = self.detect(heatmap.detach(), orientation.detach())
            _e, det_cast, det_logits = self.cast_agents(crop_map, det[..., 1:3], det[..., 3])
            out.update({"detections": det, "forecast": rotate(det_cast, det[..., 3, None]) + det[..., None, None, 1:3],
                        "forecast_p": torch.sigmoid(det_logits)})
        if aux:
            out.update({"seg_front": seg, "crop_features": crop_map, **maps, "ego_cast": ego_cast[:, 0],
                        "ego_command_logits": ego_logits[:, 0], "plans": torch.stack(plans, dim=1)})
        return out

    def other_vehicles(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """The boxes whose futures are planner labels: vehicles within ``other_range_m`` seen at all T
        future times (LAV's filter), gathered to the front of each sample: boxes (B, N, 7), futures
        (B, N, T, 2) and the validity mask (B, N), N the most any sample has (so only they are cropped)."""
        boxes = batch["boxes"].float()
        valid = (batch["boxes_mask"].bool() & (boxes[..., 0] == VEHICLE) & batch["box_futures_mask"].bool().all(dim=-1)
                 & (torch.hypot(boxes[..., 1], boxes[..., 2]) < self.config.other_range_m))
        n = int(valid.sum(dim=1).max()) if valid.numel() else 0
        order = torch.argsort((~valid).to(torch.uint8), dim=1, stable=True)[:, :n]
        take = order[..., None]
        return (boxes.gather(1, take.expand(-1, -1, boxes.shape[-1])),
                batch["box_futures"].float().gather(1, take[..., None].expand(-1, -1, *batch["box_futures"].shape[-2:])),
                valid.gather(1, order))

    def other_vehicle_loss(self, casts: Tensor, logits: Tensor, boxes: Tensor, futures: Tensor, valid: Tensor
                           ) -> tuple[Tensor, Tensor, Tensor]:
        """LAV's all-vehicle planner terms for the other vehicles: the mean over ``valid`` (B, N) of
        the minimum over branches of the L1 between ``casts`` (B, N, K, T, 2), in each vehicle's
        frame, and its future ``futures`` (B, N, T, 2, ego frame) turned into that frame (box
        ``x, y, yaw`` columns 1-3 of ``boxes``); the BCE of the command ``logits`` (B, N, K) to
        the winning branch; and that branch (B, N)."""
        local = rotate(futures - boxes[..., None, 1:3], -boxes[..., 3])
        l1 = (casts - local[:, :, None]).abs().mean(dim=(-1, -2))  # (B, N, K)
        best, winner = l1.min(dim=-1)
        target = F.one_hot(winner, casts.shape[2]).to(logits.dtype)
        bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none").mean(dim=-1)
        return L.masked_mean(best, valid), L.masked_mean(bce, valid), winner

    def loss(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        cfg = self.config
        gt = batch["waypoints"].float()
        command = batch["command"].float()
        plans = out["plans"]
        terms = {"plan": cfg.w_plan * (plans - gt[:, None]).abs().mean()}
        cast_at_command = (out["ego_cast"] * command[:, :, None, None]).sum(dim=1)
        terms["cast"] = cfg.w_cast * L.waypoint_l1(cast_at_command, gt)
        boxes, futures, valid = self.other_vehicles(batch)
        _e, casts, logits = self.cast_agents(out["crop_features"], boxes[..., 1:3], boxes[..., 3])
        other, other_cmd, _w = self.other_vehicle_loss(casts, logits, boxes, futures, valid)
        terms["other"] = cfg.w_other * other
        ego_cmd = F.binary_cross_entropy_with_logits(out["ego_command_logits"], command)
        terms["command"] = cfg.w_command * (ego_cmd + other_cmd)
        terms["brake"] = cfg.w_brake * F.binary_cross_entropy(out["p_brake"].clamp(1e-6, 1 - 1e-6), self.brake_target(batch))
        terms["semantic"] = cfg.w_semantic * F.cross_entropy(out["seg_front"], L.resize_labels(batch["seg_front"], self.seg_size))
        grid = tuple(out["seg_bev"].shape[-2:])
        terms["bev"] = cfg.w_bev * F.cross_entropy(out["seg_bev"], L.resize_labels(batch["seg_bev"], grid), weight=self.bev_w)
        terms.update(self._detection_loss(out, batch, grid))
        terms["total"] = torch.stack(list(terms.values())).sum()
        return terms

    def brake_target(self, batch: Mapping[str, Tensor]) -> Tensor:
        """(B,) float: 1 where the waypoint label (the expert's plan or drive) is slower than the controller's brake speed."""
        return (L.plan_speed(batch["waypoints"].float()) < self.config.controller.brake_speed).float()

    def _detection_loss(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor], grid: tuple[int, int]) -> dict[str, Tensor]:
        w = self.config.w_detection
        boxes, mask = batch["boxes"].float(), batch["boxes_mask"].bool()
        heat_terms, size_terms, ori_terms = [], [], []
        for cls in (VEHICLE, PEDESTRIAN):
            heat, (b, r, c), reg = centernet_targets(boxes, mask, grid, self.sensors, (cls,))
            heat_terms.append(L.gaussian_focal_loss(out["heatmap"][:, cls], heat))
            if len(b):
                yaw = (reg["yaw_bin"] + 0.5) * (2 * math.pi / N_YAW_BINS) + reg["yaw_res"] - math.pi  # the box yaw, mod 2 pi
                size_terms.append(F.l1_loss(out["size"][b, :, r, c], reg["size"]))
                ori_terms.append(F.l1_loss(out["orientation"][b, :, r, c], torch.stack([torch.cos(yaw), torch.sin(yaw)], dim=1)))
        zero = out["size"].sum() * 0.0 + out["orientation"].sum() * 0.0
        return {"heatmap": w * torch.stack(heat_terms).sum(),
                "size": w * (torch.stack(size_terms).sum() if size_terms else zero),
                "orientation": w * (torch.stack(ori_terms).sum() if ori_terms else zero)}

    def validation_counts(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, tuple[float, float]]:
        """Open-loop quality of the parts LAV adds: ``other_min_ade_m`` (the best branch's mean
        error on the other vehicles' futures, m), ``brake_accuracy`` of the brake classifier."""
        boxes, futures, valid = self.other_vehicles(batch)
        _e, casts, _l = self.cast_agents(out["crop_features"], boxes[..., 1:3], boxes[..., 3])
        local = rotate(futures - boxes[..., None, 1:3], -boxes[..., 3])
        ade = (casts - local[:, :, None]).norm(dim=-1).mean(dim=-1).min(dim=-1).values
        brake_ok = ((out["p_brake"] > self.config.controller.brake_prob).float() == self.brake_target(batch)).float()
        return {"other_min_ade_m": (float((ade.detach() * valid).sum()), float(valid.sum())),
                "brake_accuracy": (float(brake_ok.sum()), float(len(brake_ok)))}

    def controller(self) -> LAVController:
        return LAVController(self.config.controller, self.control_dt)


@register_model
def lav(preset: str = "cpu", sensors: SensorConfig | Mapping[str, Any] | None = None, **overrides: Any) -> LAV:
    """LAV-like: camera semantics painted into the BEV LiDAR, detection, one planner for the ego and
    every other vehicle (trained on all their futures), brake classifier, LAV's controller."""
    cfg, sensors = preset_config(LAVConfig(), preset, PAPER, overrides, sensors, PAPER_SENSORS)
    return LAV("lav", cfg, sensors, preset)
