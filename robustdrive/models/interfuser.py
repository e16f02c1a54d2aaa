"""InterFuser: a token transformer over camera, focus view and LiDAR, an object density map, a
traffic-state query and a safety controller (models.md §3).

Each view is encoded by a backbone (the camera and its focus view share one), projected to
``d_model`` and flattened to tokens plus one global (mean) token per view, with a 2-D sine
positional encoding, a learned view embedding and a learned global embedding. A post-norm
transformer encoder-decoder decodes three kinds of learned queries: a grid of BEV cells (with a
sine encoding of their position) -> the 7-channel object density map; one traffic-state query ->
red light and stop sign; four waypoint queries -> a GRU (initial state from the goal point and
speed) whose cumulative sum gives the waypoints. Driving uses :class:`SafetyController`;
``interfuser_pid`` drives the same network with P-CSG's PID controller, as the paper's attack table
does ("Interfuser*").

Differences to the original, for this simulator: one front camera (no side cameras); the focus
view is the central crop of the same image; the waypoints are the contract's 4 timed ones (not
10 route points), so the GRU also sees the speed; no junction head (no label, and its gate is
always open in the original); plain L1 on the 4 waypoints.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from robustdrive.models import losses as L
from robustdrive.models._registry import register_model
from robustdrive.models.controllers import (
    HALF_LENGTH_SCALE_M,
    HALF_WIDTH_SCALE_M,
    SPEED_SCALE_MPS,
    Controller,
    DensityGrid,
    PIDConfig,
    PIDController,
    SafetyConfig,
    SafetyController,
    density_peaks,
)
from robustdrive.models.encoders import make_encoder
from robustdrive.models.heads import MLP
from robustdrive.models.policy import DrivingPolicy, preset_config
from robustdrive.sim.sensors import SensorConfig

N_VIEWS = 3  # front, focus, LiDAR
DENSITY_LOSSES = ("balanced_bce", "balanced_l1")
DRIVE_WITH = ("safety", "pid")  # InterFuser's safety controller; P-CSG's PID (the paper's Interfuser* of Table 4)


@dataclass(frozen=True)
class InterFuserConfig:
    """InterFuser; the defaults are the ``cpu`` preset ("InterFuser-lite")."""

    image_encoder: str = "lite"  # "lite" or "resnet50"
    lidar_encoder: str = "lite"  # "lite" or "resnet18"
    lite_widths: tuple[int, int, int, int] = (16, 32, 64, 128)  # ResNet-lite stage widths
    d_model: int = 64  # token width (paper 256)
    n_head: int = 4  # attention heads (8)
    ffn_dim: int = 256  # transformer MLP width (2048)
    enc_layers: int = 2  # encoder layers (6)
    dec_layers: int = 2  # decoder layers (6)
    dropout: float = 0.0  # transformer dropout (paper 0.1; off in the cpu preset, where it costs ~15% of a step)
    focus_fraction: tuple[float, float] = (0.5, 0.5)  # focus view: central crop, fraction of rows and columns
    grid: DensityGrid = field(default_factory=DensityGrid)  # density map geometry: 8 x 8 cells of 2.5 m (paper 20 x 20 of 1 m)
    speed_embed: int = 16  # speed features concatenated to each grid query's output
    gru_hidden: int = 64
    w_traffic: float = 0.5  # loss weights (InterFuser train.py)
    w_waypoints: float = 0.2
    w_velocity: float = 0.05
    w_light: float = 0.1
    w_stop: float = 0.01
    light_label_range_m: float = 15.0  # a red light is the ego's only within this distance before its stop line, m (see traffic_light_target)
    density_loss: str = "balanced_bce"  # occupancy term of the density map: one of DENSITY_LOSSES (see InterFuser.loss)
    controller: SafetyConfig = field(default_factory=SafetyConfig)
    drive_with: str = "safety"  # one of DRIVE_WITH: InterFuser's safety controller, or P-CSG's PID on the waypoints

    def __post_init__(self) -> None:
        if self.density_loss not in DENSITY_LOSSES:
            raise ValueError(f"unknown density_loss {self.density_loss!r}; valid: {', '.join(DENSITY_LOSSES)}")
        if self.drive_with not in DRIVE_WITH:
            raise ValueError(f"unknown drive_with {self.drive_with!r}; valid: {', '.join(DRIVE_WITH)}")


PAPER = {"image_encoder": "resnet50", "lidar_encoder": "resnet18", "d_model": 256, "n_head": 8, "ffn_dim": 2048, "enc_layers": 6,
         "dec_layers": 6, "dropout": 0.1, "grid": DensityGrid(rows=20, cols=20, cell_m=1.0, x_max_m=18.0), "speed_embed": 32,
         "density_loss": "balanced_l1"}
PAPER_SENSORS = SensorConfig(camera_height_px=224, camera_width_px=224, camera_fov_deg=76.0, bev_height_px=224, bev_width_px=224,
                             bev_forward_m=28.0, bev_lateral_m=14.0)
# InterFuser: a 224 x 224 crop of its resized 100-degree front camera (about 76 degrees); LiDAR 28 m at 8 px/m


def sine_position_2d(h: int, w: int, dim: int, device: torch.device | None = None) -> Tensor:
    """DETR's 2-D sine positional encoding of an h x w grid: (h * w, dim), half for rows, half for columns."""
    half = dim // 2
    freq = 10000.0 ** (2 * (torch.arange(half, device=device) // 2) / half)
    ys = (torch.arange(h, device=device, dtype=torch.float32) + 1) / h * 2 * math.pi
    xs = (torch.arange(w, device=device, dtype=torch.float32) + 1) / w * 2 * math.pi
    py, px = ys[:, None] / freq, xs[:, None] / freq
    py = torch.where(torch.arange(half, device=device) % 2 == 0, py.sin(), py.cos())
    px = torch.where(torch.arange(half, device=device) % 2 == 0, px.sin(), px.cos())
    return torch.cat([py[:, None, :].expand(h, w, half), px[None, :, :].expand(h, w, half)], dim=-1).reshape(h * w, 2 * half)


def density_targets(boxes: Tensor, mask: Tensor, grid: DensityGrid) -> Tensor:
    """(B, rows, cols, 7) density-map targets (encoding of :class:`DensityGrid`) from the ``boxes``
    label: each actor belongs to the cell that holds its centre (the nearest one wins a shared cell);
    ``p = (r / max(r, d)) ** 0.5`` with d its distance to the cell centre and r half a cell
    (InterFuser's ``(0.5 / max(0.5, d)) ** 0.5`` at 1 m cells)."""
    dev, dt = boxes.device, boxes.dtype
    x, y = boxes[..., 1], boxes[..., 2]
    half_w = grid.cols * grid.cell_m / 2
    row = torch.floor((grid.x_max_m - x) / grid.cell_m)
    col = torch.floor((half_w - y) / grid.cell_m)
    valid = mask & (row >= 0) & (row < grid.rows) & (col >= 0) & (col < grid.cols)
    centres = torch.as_tensor(grid.centres(), device=dev, dtype=dt)  # (R, C, 2)
    r_idx = torch.arange(grid.rows, device=dev)[:, None]
    c_idx = torch.arange(grid.cols, device=dev)[None, :]
    own = valid[..., None, None] & (row[..., None, None] == r_idx) & (col[..., None, None] == c_idx)  # (B, N, R, C)
    dist = torch.hypot(x[..., None, None] - centres[..., 0], y[..., None, None] - centres[..., 1])
    dist = torch.where(own, dist, torch.full_like(dist, math.inf))
    dmin, arg = dist.min(dim=1)  # (B, R, C)
    occupied = torch.isfinite(dmin)
    r0 = grid.cell_m / 2
    p = torch.where(occupied, (r0 / dmin.clamp_min(r0)).sqrt(), torch.zeros_like(dmin))
    pick = torch.gather(boxes, 1, arg.flatten(1)[..., None].expand(-1, -1, boxes.shape[-1])).view(*arg.shape, boxes.shape[-1])
    enc = torch.stack([
        p,
        0.5 + (pick[..., 1] - centres[..., 0]) / grid.cell_m,
        0.5 + (pick[..., 2] - centres[..., 1]) / grid.cell_m,
        torch.remainder(pick[..., 3], 2 * math.pi) / (2 * math.pi),
        pick[..., 4] / 2 / HALF_LENGTH_SCALE_M,
        pick[..., 5] / 2 / HALF_WIDTH_SCALE_M,
        pick[..., 6] / SPEED_SCALE_MPS,
    ], dim=-1).clamp(0, 1)
    return torch.where(occupied[..., None], enc, torch.zeros_like(enc))


def traffic_light_target(light_state: Tensor, stop_line_x: Tensor, range_m: float) -> Tensor:
    """InterFuser's traffic-light label (B,) long: 1 when the ego's light is red or yellow and its
    stop line is 0 to ``range_m`` ahead. CARLA reports a light to the ego only inside the light's
    trigger volume at the stop line (``is_at_traffic_light``); labelling a red light at any distance
    teaches the head to fire 35-70 m early, and the safety controller then brakes that far out."""
    light = light_state.long()
    red = (light == L.LIGHT_RED) | (light == L.LIGHT_YELLOW)
    x = stop_line_x.float()
    return (red & (x >= 0.0) & (x < range_m)).long()


class Attention(nn.Module):
    """Multi-head attention of queries ``x`` over ``memory`` (self-attention when it is ``x``)."""

    def __init__(self, dim: int, n_head: int, dropout: float):
        super().__init__()
        self.n_head, self.dropout = n_head, dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: Tensor, memory: Tensor) -> Tensor:
        b, t, c = x.shape
        h = self.n_head
        q = self.q(x).view(b, t, h, c // h).transpose(1, 2)
        k, v = self.kv(memory).view(b, memory.shape[1], 2, h, c // h).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.out(y.transpose(1, 2).reshape(b, t, c))


class TransformerLayer(nn.Module):
    """Post-norm (DETR) layer: self-attention, optional cross-attention to a memory, GELU MLP."""

    def __init__(self, dim: int, n_head: int, ffn_dim: int, dropout: float, cross: bool):
        super().__init__()
        self.self_attn = Attention(dim, n_head, dropout)
        self.cross_attn = Attention(dim, n_head, dropout) if cross else None
        self.mlp = nn.Sequential(nn.Linear(dim, ffn_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn_dim, dim))
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(3 if cross else 2))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, memory: Tensor | None = None) -> Tensor:
        x = self.norms[0](x + self.drop(self.self_attn(x, x)))
        if self.cross_attn is not None:
            x = self.norms[1](x + self.drop(self.cross_attn(x, memory)))
        return self.norms[-1](x + self.drop(self.mlp(x)))


class InterFuser(DrivingPolicy):
    """InterFuser (scaled by the preset) with its safety controller."""

    family = "interfuser"

    def __init__(self, name: str, cfg: InterFuserConfig, sensors: SensorConfig, preset: str):
        super().__init__(name, sensors, preset, cfg)
        d, g = cfg.d_model, cfg.grid
        self.image = make_encoder(cfg.image_encoder, 3, cfg.lite_widths)
        self.lidar = make_encoder(cfg.lidar_encoder, 2, cfg.lite_widths)
        self.proj_image = nn.Conv2d(self.image.out_channels, d, 1)
        self.proj_lidar = nn.Conv2d(self.lidar.out_channels, d, 1)
        self.view_embed = nn.Parameter(torch.randn(N_VIEWS, d) * 0.02)
        self.global_embed = nn.Parameter(torch.randn(1, d) * 0.02)
        self.encoder = nn.ModuleList(TransformerLayer(d, cfg.n_head, cfg.ffn_dim, cfg.dropout, cross=False) for _ in range(cfg.enc_layers))
        self.decoder = nn.ModuleList(TransformerLayer(d, cfg.n_head, cfg.ffn_dim, cfg.dropout, cross=True) for _ in range(cfg.dec_layers))
        self.n_grid = g.rows * g.cols
        self.queries = nn.Parameter(torch.randn(self.n_grid + 1 + 4, d) * 0.02)
        self.query_pos = nn.Parameter(torch.randn(1 + 4, d) * 0.02)  # traffic + waypoint queries; grid uses sine
        self.register_buffer("grid_pos", sine_position_2d(g.rows, g.cols, d), persistent=False)
        self.speed_fc = nn.Linear(1, cfg.speed_embed)
        self.density_head = MLP([d + cfg.speed_embed, 64, 7])
        self.light_head = nn.Linear(d, 2)
        self.stop_head = nn.Linear(d, 2)
        self.gru_init = nn.Linear(3, cfg.gru_hidden)
        self.gru = nn.GRU(d, cfg.gru_hidden, batch_first=True)
        self.wp_out = nn.Linear(cfg.gru_hidden, 2)

    def _tokens(self, fmap: Tensor, view: int) -> Tensor:
        """(B, d, h, w) -> (B, h * w + 1, d): positional + view embedded cells and the global token."""
        d, h, w = fmap.shape[1:]
        cells = fmap.flatten(2).transpose(1, 2) + sine_position_2d(h, w, d, fmap.device) + self.view_embed[view]
        glob = fmap.mean(dim=(2, 3))[:, None] + self.view_embed[view] + self.global_embed
        return torch.cat([cells, glob], dim=1)

    def forward(self, feats: Mapping[str, Tensor], aux: bool = True) -> dict[str, Tensor]:
        cfg = self.config
        rgb = self.normalize_rgb(feats["rgb"])
        h, w = rgb.shape[-2:]
        fh, fw = max(1, round(h * cfg.focus_fraction[0])), max(1, round(w * cfg.focus_fraction[1]))
        focus = rgb[:, :, (h - fh) // 2:(h - fh) // 2 + fh, (w - fw) // 2:(w - fw) // 2 + fw]
        tokens = torch.cat([
            self._tokens(self.proj_image(self.image(rgb)[-1]), 0),
            self._tokens(self.proj_image(self.image(focus)[-1]), 1),
            self._tokens(self.proj_lidar(self.lidar(feats["lidar_bev"])[-1]), 2),
        ], dim=1)
        memory = tokens
        for layer in self.encoder:
            memory = layer(memory)
        b = rgb.shape[0]
        q = (self.queries + torch.cat([self.grid_pos, self.query_pos], dim=0)).expand(b, -1, -1)
        for layer in self.decoder:
            q = layer(q, memory)
        speed = feats["speed"][:, None]
        grid_out = q[:, :self.n_grid]
        sp = self.speed_fc(speed)[:, None].expand(-1, self.n_grid, -1)
        g = cfg.grid
        density = torch.sigmoid(self.density_head(torch.cat([grid_out, sp], dim=-1))).view(b, g.rows, g.cols, 7)
        traffic = q[:, self.n_grid]
        light, stop = self.light_head(traffic), self.stop_head(traffic)
        h0 = self.gru_init(torch.cat([feats["target_point"], speed], dim=1))[None]
        steps, _ = self.gru(q[:, self.n_grid + 1:], h0)
        waypoints = torch.cumsum(self.wp_out(steps), dim=1)
        return {"waypoints": waypoints, "density": density, "light": light, "stop_sign": stop,
                "p_red": light.softmax(dim=1)[:, 1], "p_stop": stop.softmax(dim=1)[:, 1]}

    def loss(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """InterFuser's weighted terms. The occupancy channel of the density map is scored by
        ``density_loss``:

        - "balanced_l1", the original: the mean L1 over the occupied cells plus the mean over the
          empty ones. L1 is linear in the prediction, so its minimiser is a step: p = 1 wherever
          P(object) exceeds the occupied-cell rate (~1 % here). The head marks every cell that could
          hold an object (~6 a frame at 8 % precision) and the safety controller brakes for phantoms.
        - "balanced_bce" (default): the original's balance with cross-entropy in place of L1. Its
          minimiser is the smooth p = wq / (wq + 1 - q) of the posterior q (w the empty-to-occupied
          ratio): a monotone score that a threshold can cut (``robustdrive calibrate`` picks
          ``SafetyConfig.peak_p`` and ``local_p``). The balance matters: a plain cross-entropy
          averaged over all cells leaves the rare occupied cells ~1 % of the gradient (recall
          0.02-0.12 after 2-3 epochs here)."""
        cfg = self.config
        target = density_targets(batch["boxes"].float(), batch["boxes_mask"].bool(), cfg.grid)
        pred = out["density"]
        pos = (target[..., :1] > 0.01)
        p, t = pred[..., :1], target[..., :1]
        if cfg.density_loss == "balanced_l1":
            occupancy = 0.5 * L.masked_l1(p, t, pos) + 0.5 * L.masked_l1(p, t, ~pos)
        else:
            bce = F.binary_cross_entropy(p.clamp(1e-6, 1 - 1e-6), t, reduction="none")
            occupancy = 0.5 * L.masked_mean(bce, pos) + 0.5 * L.masked_mean(bce, ~pos)
        traffic = 0.5 * occupancy + 0.5 * L.masked_l1(pred[..., 1:6], target[..., 1:6], pos)
        terms = {
            "traffic": cfg.w_traffic * traffic,
            "wp": cfg.w_waypoints * L.waypoint_l1(out["waypoints"], batch["waypoints"].float()),
            "velocity": cfg.w_velocity * L.masked_l1(pred[..., 6:], target[..., 6:], pos),
            "light": cfg.w_light * F.cross_entropy(out["light"], self.light_target(batch)),
            "stop_sign": cfg.w_stop * F.cross_entropy(out["stop_sign"], batch["stop_sign"].long()),
        }
        terms["total"] = torch.stack(list(terms.values())).sum()
        return terms

    def light_target(self, batch: Mapping[str, Tensor]) -> Tensor:
        """(B,) long: the traffic-light label the light head learns (and is validated against)."""
        return traffic_light_target(batch["light_state"], batch["stop_line_x"], self.config.light_label_range_m)

    def controller(self) -> Controller:
        if self.config.drive_with == "pid":
            return PIDController(PIDConfig.pcsg(), self.sensors, self.control_dt)
        return SafetyController(self.config.controller, self.config.grid, self.control_dt)

    def validation_counts(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, tuple[float, float]]:
        """Detection quality of the density map as the safety controller decodes it, per cell:
        ``density_precision`` and ``density_recall`` of the object cells, ``density_objects`` per frame
        (sums and counts for the trainer's running means)."""
        found, target = self.object_cells(out["density"]), self.labelled_cells(batch)
        hit = float((found & target).sum())
        return {"density_precision": (hit, float(found.sum())), "density_recall": (hit, float(target.sum())),
                "density_objects": (float(found.sum()), float(target.shape[0]))}

    def object_cells(self, density: Tensor, peak_p: float | None = None, local_p: float | None = None) -> np.ndarray:
        """(B, rows, cols) bool: the cells the safety controller decodes as objects from ``density``
        (with its thresholds, or these)."""
        c = self.config.controller
        peak_p, local_p = c.peak_p if peak_p is None else peak_p, c.local_p if local_p is None else local_p
        near_rows = c.near_rows(self.config.grid)
        return np.stack([density_peaks(d, peak_p, local_p, near_rows) for d in density.detach().cpu().numpy()])

    def labelled_cells(self, batch: Mapping[str, Tensor]) -> np.ndarray:
        """(B, rows, cols) bool: the cells that hold an actor's centre in the ``boxes`` label."""
        return (density_targets(batch["boxes"].float(), batch["boxes_mask"].bool(), self.config.grid)[..., 0] > 0).numpy()


@register_model
def interfuser(preset: str = "cpu", sensors: SensorConfig | Mapping[str, Any] | None = None, **overrides: Any) -> InterFuser:
    """InterFuser: token transformer, object density map, traffic-state query, safety controller."""
    cfg, sensors = preset_config(InterFuserConfig(), preset, PAPER, overrides, sensors, PAPER_SENSORS)
    return InterFuser("interfuser", cfg, sensors, preset)


@register_model
def interfuser_pid(preset: str = "cpu", sensors: SensorConfig | Mapping[str, Any] | None = None, **overrides: Any) -> InterFuser:
    """The paper's "Interfuser*" (attack table): interfuser's network driven by P-CSG's PID
    controller instead of its safety controller, "to ensure a fair comparison". It drives the
    ``interfuser`` checkpoint (``_zoo.SHARED_WEIGHTS``): the weights are the same, only the control
    law differs."""
    cfg, sensors = preset_config(InterFuserConfig(), preset, PAPER, {**overrides, "drive_with": "pid"}, sensors, PAPER_SENSORS)
    return InterFuser("interfuser_pid", cfg, sensors, preset)
