"""WOR-like policy ("Learning to drive from a world on rails", Chen, Koltun and Krähenbühl, ICCV 2021;
reference/lav_wor.md §2): a camera (+ LiDAR and target point, the inputs every family reads)
policy distilled from action values, with its own controller (no waypoint PID).

The pipeline (robustdrive.training.rails trains it):

1. :class:`EgoModel`, WOR's stage 0: a kinematic bicycle whose parameters (wheelbases, steer gain,
   throttle and brake accelerations) are fitted to logged driving with random actions.
2. Action values ``Q(s, a)`` for a discretised action set (:data:`N_ACTIONS` = steer values x
   throttle values, plus brake) from a Bellman backup over logged expert episodes, the other
   agents replayed "on rails" from the log and the ego moved by the fitted ego model.
3. This module's :class:`WOR`: logits for every command and speed bin (WOR's output layout: steer,
   throttle and brake logits; a joint action's logit is its steer + throttle logit), trained by
   KL(softmax(Q / tau) || policy) at the frame's command over all speed bins.

Acting (WOR's image agent): the logits of the current command are interpolated between the speed
bins at the current speed; P(brake) > ``brake_threshold`` brakes fully, otherwise the control is
the expectation of steer and throttle over the non-brake actions (``act="expectation"``) or the
arg-max action (``act="argmax"``), with a throttle cut above a speed limit.

The outputs carry ``waypoints`` too, which WOR has not: the ego model rolled forward under the
expected control for 4 x 0.5 s (an adaptation, DESIGN's waypoint contract): the attack meter,
the validation ADE and the waypoint objectives (``expert_l1``, ``deviation``, ``authors_ref``) read
them, while the controller reads only the action distribution. WOR's own attack objectives, on the
action distribution, are in robustdrive.attacks.losses (``action_kl``, ``action_expert``,
``action_ref``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from robustdrive.models._registry import register_model
from robustdrive.models.contract import N_COMMANDS, N_WAYPOINTS, WAYPOINT_DT_S
from robustdrive.models.controllers import Controller
from robustdrive.models.encoders import PooledEncoder, make_encoder
from robustdrive.models.heads import MLP
from robustdrive.models.policy import DrivingPolicy, preset_config
from robustdrive.sim.sensors import SensorConfig

ACTS = ("expectation", "argmax")


@dataclass(frozen=True)
class EgoModelConfig:
    """WOR's ego model: a kinematic bicycle in the ego frame (x forward, y left, yaw counter-clockwise).
    One step is one policy period integrated in ``substeps`` Euler steps. The defaults are the
    starting guess of the fit; a zoo card holds the fitted values."""

    front_wb_m: float = 1.0  # centre of mass to the front axle, m
    rear_wb_m: float = 1.0  # centre of mass to the rear axle, m
    steer_gain_rad: float = 0.5  # front-wheel angle at steer = 1, rad
    throttle_accel_mps2: float = 2.0  # acceleration at throttle = 1 from standstill, m/s^2
    throttle_speed_per_s: float = 0.0  # change of that acceleration with speed, 1/s (per unit throttle)
    drag_per_s: float = 0.0  # speed-proportional deceleration, 1/s
    brake_accel_mps2: float = -4.0  # acceleration at brake = 1 (negative), m/s^2
    dt_s: float = 0.1  # one step, s (the policy period)
    substeps: int = 2  # Euler steps per step (the simulator's physics ticks per policy step)


EGO_PARAMS = ("front_wb_m", "rear_wb_m", "steer_gain_rad", "throttle_accel_mps2", "throttle_speed_per_s", "drag_per_s",
              "brake_accel_mps2")  # the fitted fields of EgoModelConfig


class EgoModel(nn.Module):
    """Differentiable kinematic bicycle: ``step(state, control)`` with state (..., 4) = x, y, yaw, speed
    and control (..., 3) = steer (+ left), throttle, brake. ``learnable`` makes the parameters
    trainable (the fit); otherwise they are fixed buffers (inside a policy)."""

    def __init__(self, cfg: EgoModelConfig = EgoModelConfig(), learnable: bool = False):
        super().__init__()
        self.dt_s, self.substeps = float(cfg.dt_s), int(cfg.substeps)
        for name in EGO_PARAMS:
            value = torch.tensor(float(getattr(cfg, name)))
            if learnable:
                setattr(self, name, nn.Parameter(value))
            else:
                self.register_buffer(name, value, persistent=False)

    def config(self) -> EgoModelConfig:
        """The current parameters as a config (what a card records)."""
        return EgoModelConfig(**{n: round(float(getattr(self, n).detach()), 5) for n in EGO_PARAMS}, dt_s=self.dt_s, substeps=self.substeps)

    def step(self, state: Tensor, control: Tensor, dt_s: float | None = None) -> Tensor:
        """The state after holding ``control`` for ``dt_s`` (default one step), integrated at the model's substep."""
        x, y, yaw, v = state.unbind(-1)
        steer, throttle, brake = control.unbind(-1)
        total = self.dt_s if dt_s is None else float(dt_s)
        n = max(1, round(total / self.dt_s * self.substeps))
        h = total / n
        ratio = self.rear_wb_m / (self.front_wb_m + self.rear_wb_m)
        beta = torch.atan(ratio * torch.tan(self.steer_gain_rad * steer))
        for _ in range(n):
            accel = throttle * (self.throttle_accel_mps2 + self.throttle_speed_per_s * v) - self.drag_per_s * v + self.brake_accel_mps2 * brake
            x = x + v * torch.cos(yaw + beta) * h
            y = y + v * torch.sin(yaw + beta) * h
            yaw = yaw + v / self.rear_wb_m * torch.sin(beta) * h
            v = torch.relu(v + accel * h)
        return torch.stack([x, y, yaw, v], dim=-1)

    def rollout(self, state: Tensor, control: Tensor, n: int, dt_s: float) -> Tensor:
        """States (..., n, 4) after each of ``n`` periods of ``dt_s`` holding ``control``."""
        out = []
        for _ in range(n):
            state = self.step(state, control, dt_s)
            out.append(state)
        return torch.stack(out, dim=-2)


@dataclass(frozen=True)
class ActionSpace:
    """WOR's discrete actions: every (steer, throttle) pair, then one brake action (steer 0, throttle 0, brake 1)."""

    steer: tuple[float, ...] = (-0.7, -0.4, -0.2, -0.08, 0.0, 0.08, 0.2, 0.4, 0.7)  # steer values (+ left); WOR: 9 in [-1, 1]
    throttle: tuple[float, ...] = (0.0, 0.5, 1.0)  # throttle values

    @property
    def n(self) -> int:
        return len(self.steer) * len(self.throttle) + 1

    def controls(self) -> np.ndarray:
        """(n, 3) float32 ``[steer, throttle, brake]`` of each action; row ``i * len(throttle) + j`` is
        (steer i, throttle j), the last row brakes."""
        rows = [(s, t, 0.0) for s in self.steer for t in self.throttle] + [(0.0, 0.0, 1.0)]
        return np.array(rows, np.float32)


N_ACTIONS = ActionSpace().n  # 28 with the default action space, as WOR's


@dataclass(frozen=True)
class WORControllerConfig:
    """WOR's image-agent rules, on our speeds."""

    act: str = "expectation"  # "expectation" (steer and throttle expected over the non-brake actions) or "argmax"
    brake_threshold: float = 0.5  # P(brake) above which the car brakes fully
    max_speed_mps: float = 7.0  # throttle cut above this speed (WOR: 20 km/h)
    max_speed_turn_mps: float = 5.0  # ... and on a turn command (WOR: 10 km/h)


@dataclass(frozen=True)
class WORConfig:
    """WOR-like policy; the defaults are the ``cpu`` preset."""

    image_encoder: str = "lite"  # "lite" or "resnet34" (WOR's wide camera backbone)
    lidar_encoder: str = "lite"  # "lite" or "resnet18"
    lite_widths: tuple[int, int, int, int] = (16, 32, 64, 128)  # ResNet-lite stage widths
    feat_dim: int = 128  # per-modality embedding
    hidden: tuple[int, ...] = (256, 256)  # MLP after the concatenation (WOR: 256, 256)
    speed_bins_mps: tuple[float, ...] = (0.0, 8.0 / 3.0, 16.0 / 3.0, 8.0)  # speeds the action values are labelled at (WOR: 4 over 0-8 m/s)
    actions: ActionSpace = field(default_factory=ActionSpace)
    temperature: float = 0.05  # tau of the distillation target softmax(Q / tau) (WOR: 0.01 on its reward scale)
    ego: EgoModelConfig = field(default_factory=EgoModelConfig)  # the fitted ego model (rolls out the waypoints)
    controller: WORControllerConfig = field(default_factory=WORControllerConfig)

    def __post_init__(self) -> None:
        if self.controller.act not in ACTS:
            raise ValueError(f"unknown act {self.controller.act!r}; valid: {', '.join(ACTS)}")
        if len(self.speed_bins_mps) < 2 or any(b <= a for a, b in zip(self.speed_bins_mps, self.speed_bins_mps[1:])):
            raise ValueError(f"speed_bins_mps must be at least two increasing speeds, got {self.speed_bins_mps}")
        if not self.temperature > 0:
            raise ValueError(f"temperature must be positive, got {self.temperature!r}")


PAPER = {"image_encoder": "resnet34", "lidar_encoder": "resnet18", "feat_dim": 512}
PAPER_SENSORS = SensorConfig(camera_height_px=192, camera_width_px=480, camera_fov_deg=100.0, bev_height_px=256, bev_width_px=256)
# WOR's wide camera is 480 x 192 (three stitched 160 x 240 views cropped); the BEV as the other paper presets


def speed_weights(speed: Tensor, bins: Tensor) -> Tensor:
    """(B, S) linear-interpolation weights of each speed between the bins (clamped at the ends)."""
    s = speed.clamp(float(bins[0]), float(bins[-1]))
    idx = torch.searchsorted(bins, s.contiguous(), right=True).clamp(1, len(bins) - 1)
    lo, hi = bins[idx - 1], bins[idx]
    frac = (s - lo) / (hi - lo)
    w = torch.zeros(s.shape[0], len(bins), dtype=speed.dtype, device=speed.device)
    w.scatter_(1, (idx - 1)[:, None], (1 - frac)[:, None])
    w.scatter_add_(1, idx[:, None], frac[:, None])
    return w


class WOR(DrivingPolicy):
    """Camera + LiDAR + target point -> per-command, per-speed-bin action logits -> WOR's controller."""

    family = "wor"
    original_frame = "tf22"  # WOR works in CARLA's vehicle frame (x forward, y right): where authors_ref is read
    trains_on_frames = False  # its loss reads the action values robustdrive.training.rails computes, not a frame's labels

    def __init__(self, name: str, cfg: WORConfig, sensors: SensorConfig, preset: str):
        super().__init__(name, sensors, preset, cfg)
        self.image = PooledEncoder(make_encoder(cfg.image_encoder, 3, cfg.lite_widths), cfg.feat_dim)
        self.lidar = PooledEncoder(make_encoder(cfg.lidar_encoder, 2, cfg.lite_widths), cfg.feat_dim)
        self.trunk = MLP([2 * cfg.feat_dim + 2, *cfg.hidden], last_act=True)
        self.n_steer, self.n_throttle = len(cfg.actions.steer), len(cfg.actions.throttle)
        self.n_bins = len(cfg.speed_bins_mps)
        self.head = nn.Linear(cfg.hidden[-1], N_COMMANDS * self.n_bins * (self.n_steer + self.n_throttle + 1))
        self.ego_model = EgoModel(cfg.ego)
        self.register_buffer("speed_bins", torch.tensor(cfg.speed_bins_mps, dtype=torch.float32), persistent=False)
        self.register_buffer("action_controls", torch.from_numpy(cfg.actions.controls()), persistent=False)

    @property
    def n_actions(self) -> int:
        return self.n_steer * self.n_throttle + 1

    @property
    def q_shape(self) -> tuple[int, int]:
        """The shape of one frame's ``q_values`` label: (speed bins, actions)."""
        return self.n_bins, self.n_actions

    def joint_logits(self, parts: Tensor) -> Tensor:
        """(..., n_steer + n_throttle + 1) factored logits -> (..., n_actions) joint logits, as WOR:
        steer i + throttle j for the driving actions, then the brake logit."""
        steer, throttle, brake = parts.split([self.n_steer, self.n_throttle, 1], dim=-1)
        joint = (steer[..., :, None] + throttle[..., None, :]).flatten(-2)
        return torch.cat([joint, brake], dim=-1)

    def expected_control(self, logits: Tensor) -> Tensor:
        """(B, 3) differentiable control of an action distribution: the expected steer and throttle
        over the non-brake actions, and P(brake)."""
        p = logits.softmax(-1)
        p_brake = p[:, -1]
        drive = p[:, :-1] / (1 - p_brake).clamp_min(1e-6)[:, None]
        ctrl = drive @ self.action_controls[:-1, :2]
        return torch.cat([ctrl, p_brake[:, None]], dim=1)

    def nearest_action(self, waypoints: Tensor, speed: Tensor) -> Tensor:
        """(B,) index of the action whose ego-model rollout (held 4 x 0.5 s from the current speed)
        is nearest ``waypoints`` (B, T, 2) in mean distance: a plan, e.g. the expert's, in this
        policy's action set (the action_expert attack objective)."""
        b, a = speed.shape[0], self.n_actions
        start = torch.zeros(b, a, 4, device=speed.device)
        start[..., 3] = speed.float()[:, None]
        with torch.no_grad():
            states = self.ego_model.rollout(start, self.action_controls[None].expand(b, a, 3), N_WAYPOINTS, WAYPOINT_DT_S)
        t = min(waypoints.shape[1], N_WAYPOINTS)
        dist = (states[:, :, :t, :2] - waypoints[:, None, :t].float()).norm(dim=-1).mean(-1)
        return dist.argmin(dim=1)

    def forward(self, feats: Mapping[str, Tensor], aux: bool = True) -> dict[str, Tensor]:
        b = feats["rgb"].shape[0]
        x = torch.cat([self.image(self.normalize_rgb(feats["rgb"])), self.lidar(feats["lidar_bev"]),
                       feats["target_point"] / 20.0], dim=1)
        parts = self.head(self.trunk(x)).view(b, N_COMMANDS, self.n_bins, -1)
        all_logits = self.joint_logits(parts)  # (B, commands, bins, actions)
        command = feats["command"].argmax(dim=1)
        at_command = all_logits[torch.arange(b, device=all_logits.device), command]  # (B, bins, actions)
        w = speed_weights(feats["speed"].float(), self.speed_bins)
        logits = (w[:, :, None] * at_command).sum(dim=1)
        control = self.expected_control(logits)
        start = torch.stack([torch.zeros_like(feats["speed"]), torch.zeros_like(feats["speed"]), torch.zeros_like(feats["speed"]),
                             feats["speed"].float()], dim=-1)
        held = torch.stack([control[:, 0], control[:, 1] * (1 - control[:, 2]), control[:, 2]], dim=-1)
        states = self.ego_model.rollout(start, held, N_WAYPOINTS, WAYPOINT_DT_S)
        turning = ((command == 1) | (command == 2)).float()  # the controller's lower speed limit on turns
        return {"waypoints": states[..., :2], "action_logits": logits, "control": control, "command_logits": at_command,
                "turning": turning}

    def loss(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """WOR's distillation: KL(softmax(Q / tau) || softmax(logits)) at the frame's command, mean
        over the speed bins (``batch["q_values"]`` (B, bins, actions), from robustdrive.training.rails)."""
        if "q_values" not in batch:
            raise ValueError("wor trains on action values: build its data with robustdrive.training.rails "
                             "(python -m robustdrive.training.rails --data DIR --out models), not from plain frames")
        target = (batch["q_values"].float() / self.config.temperature).log_softmax(-1)
        log_p = out["command_logits"].log_softmax(-1)
        kl = (target.exp() * (target - log_p)).sum(-1).mean()
        return {"kl": kl, "total": kl}

    def validation_counts(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, tuple[float, float]]:
        """Open-loop agreement with the action values: the share of frames (at each frame's own
        speed) where the policy's arg-max action is the arg-max of Q, and whether it brakes when Q does."""
        if "q_values" not in batch:
            return {}
        w = speed_weights(batch["speed"].float(), self.speed_bins)
        q = (w[:, :, None] * batch["q_values"].float()).sum(1)
        pred, best = out["action_logits"].argmax(-1), q.argmax(-1)
        b = float(len(best))
        brake = best == self.n_actions - 1
        return {"q_argmax_accuracy": (float((pred == best).sum()), b),
                "brake_agreement": (float(((pred == self.n_actions - 1) == brake).sum()), b)}

    def controller(self) -> WORController:
        return WORController(self.config.controller, self.config.actions)


class WORController(Controller):
    """WOR's image-agent control from the action logits of one frame (no PID)."""

    def __init__(self, cfg: WORControllerConfig, actions: ActionSpace):
        self.cfg = cfg
        self.controls = actions.controls()

    def step(self, out: Mapping[str, np.ndarray], speed: float, lidar_bev: np.ndarray | None = None) -> np.ndarray:
        logits = np.asarray(out["action_logits"], np.float64)
        p = np.exp(logits - logits.max())
        p /= p.sum()
        cfg = self.cfg
        if p[-1] > cfg.brake_threshold:
            return np.array([0.0, 0.0, 1.0], np.float32)
        if cfg.act == "argmax":
            steer, throttle, brake = self.controls[int(np.argmax(p))]
            if brake > 0:
                return np.array([0.0, 0.0, 1.0], np.float32)
        else:
            drive = p[:-1] / p[:-1].sum()
            steer, throttle = drive @ self.controls[:-1, :2]
        limit = cfg.max_speed_turn_mps if float(out.get("turning", 0.0)) > 0.5 else cfg.max_speed_mps
        if speed > limit:
            throttle = 0.0
        return np.array([float(np.clip(steer, -1, 1)), float(np.clip(throttle, 0, 1)), 0.0], np.float32)


@register_model
def wor(preset: str = "cpu", sensors: SensorConfig | Mapping[str, Any] | None = None, **overrides: Any) -> WOR:
    """WOR-like: action values from a world on rails, distilled into a camera + LiDAR policy; WOR's controller."""
    cfg, sensors = preset_config(WORConfig(), preset, PAPER, overrides, sensors, PAPER_SENSORS)
    return WOR("wor", cfg, sensors, preset)

