"""WOR's training machinery ("Learning to drive from a world on rails"; reference/lav_wor.md §2):
the ego model fitted to random driving, action values from a Bellman backup over logged expert
episodes with the other agents "on rails", and the distillation of those values into the ``wor``
policy (robustdrive.models.wor).

Stage 0 (:func:`random_drives`, :func:`fit_ego_model`). The ego drives the training routes with
random actions held for ``hold_steps`` policy steps (steer U[-1, 1], throttle U[0, 1], full brake
with p = 1/28, as WOR's random collector); the kinematic bicycle of :class:`~robustdrive.models.wor.EgoModel`
is fitted to its logged poses by L1 on x, y and (cos, sin) yaw over ``horizon``-step rollouts.

Stage 1 (:func:`replay_episode`). The simulator is deterministic given route and seed, so every
shard of a collected data set is driven again (same route, seed, expert noise and traffic, no
rendering) and checked against the shard's logged speeds; the replay logs per policy frame what
the reward needs: the ego pose, every actor's box, the route's light states and pending stops.

Stage 2 (:class:`RailsGrid`, :func:`reward_maps`, :func:`label_episode`). For a logged frame t the
state grid is the ego frame at t: x, y cells (``cell_m``), yaw bins and the policy's speed bins.
The future is the log's: the actors at t + k step are where the log has them (they replay, never
react), the ego moves by the fitted model. With V_T = 0 and U_k(s) the value of arriving in s at
step k::

    U_k(s) = R_k(s) + V_k(s)   where s is free at step k, else the penalty of its cell
    Q_{k-1}(s, a) = U_k(f(s, a))   (interpolated over x, y, yaw and speed; no discount, as WOR)
    V_{k-1}(s) = max_a Q_{k-1}(s, a)

and the label is Q_0 at the ego's logged pose for every speed bin. Reward terms (WOR's, on our
privileged state): ``lane`` +1 near the route's centre line, weighted toward the lane heading and
the target speed (``speed``); ``collisions`` a penalty for cells where the ego's box overlaps a
vehicle, pedestrian or obstacle box; ``lights`` a penalty for crossing the stop line of a red
light; ``stops`` a penalty for crossing a stop sign's line before the logged ego has stopped there,
and a reward for standing in its zone; a small reward for standing still short of a hazard (WOR's
+0.1 at zero speed); leaving the route's corridor costs ``offroad_penalty``.

Not WOR's: the labels are for the logged command only (WOR labels all six commands by their lane
maps; our route gives one), the corridor is the route's (no lane changes), one camera rig (no
+-30 degree rigs), 0.5 s backup steps and a 2 s horizon.

Stage 3 (:func:`train_wor`). The ``wor`` policy is trained by the shared trainer on the collected
frames with their Q labels (:class:`QLabelledDataset`), loss KL(softmax(Q / tau) || policy).
``python -m robustdrive.training.rails --data DIR --out models`` runs all three stages.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from robustdrive.config import config_hash, strict_json
from robustdrive.models.wor import EGO_PARAMS, EgoModel, EgoModelConfig, WORConfig
from robustdrive.sim.world import EgoDynamics
from robustdrive.training.dataset import DrivingDataset
from robustdrive.training.shards import DataDirError, read_manifest, read_shard

EGO_LENGTH_M = EgoDynamics().length_m  # the simulator's ego box, for the collision test
EGO_WIDTH_M = EgoDynamics().width_m


def to_right_handed(pose: Sequence[float]) -> tuple[float, float, float]:
    """A world pose (x, y down, heading clockwise on screen) in a right-handed frame (x, y up, yaw
    counter-clockwise), where the ego frame's conventions (x forward, y left) hold."""
    x, y, h = pose
    return float(x), -float(y), -float(h)


def true_ego_model() -> EgoModelConfig:
    """The simulator's own vehicle model in the ego model's form (highway-env's kinematic bicycle:
    slip angle atan(tan(delta) / 2), yaw rate v sin(beta) / (L / 2); robustdrive.sim.world.EgoDynamics),
    for comparing a fit against."""
    d = EgoDynamics()
    half = d.length_m / 2
    return EgoModelConfig(front_wb_m=half, rear_wb_m=half, steer_gain_rad=d.max_steer_rad, throttle_accel_mps2=d.accel_max_mps2,
                          throttle_speed_per_s=-d.accel_max_mps2 / d.top_speed_mps, drag_per_s=d.drag_per_s,
                          brake_accel_mps2=-d.brake_max_mps2)


# ---------------------------------------------------------------------- stage 0: the ego model
@dataclass(frozen=True)
class EgoFitConfig:
    """Random driving and the fit of the ego model (WOR stage 0)."""

    suite: str = "train"  # routes driven at random
    frames: int = 3000  # policy frames of random driving
    hold_steps: int = 3  # policy steps an action is held (WOR: 0.25 s; ours 0.3 s at 10 Hz)
    brake_p: float = 1.0 / 28.0  # P(an action is a full brake)
    max_episode_steps: int = 300  # an episode is cut here (or ends by leaving its route)
    seed: int = 0
    horizon: int = 10  # policy steps of each rollout in the loss (WOR: 10)
    iterations: int = 100  # full-batch L-BFGS iterations (WOR: 100 epochs of Adam at lr 1e-2; seven parameters fit faster this way)
    lr: float = 1.0  # L-BFGS step scale


def random_drives(cfg: EgoFitConfig) -> dict[str, np.ndarray]:
    """Drive the suite's routes with random actions; ``states`` (N, 4) right-handed x, y, yaw, speed
    at each policy step, ``controls`` (N, 3) applied from there (NaN: no transition to learn from),
    ``episode`` (N,) ids. An episode ends at its first collision (the simulator's collision response
    pushes the car out of the obstacle, which no vehicle model explains)."""
    from robustdrive.sim.env import TownEnv
    from robustdrive.sim.routes import load_suite

    rng = np.random.default_rng(cfg.seed)
    routes = [r.id for r in load_suite(cfg.suite).routes]
    states, controls, episodes = [], [], []
    ep = 0
    while len(states) < cfg.frames:
        env = TownEnv(config={"suite": cfg.suite, "route": routes[ep % len(routes)], "render_sensors": False, "expert_labels": False})
        obs, info = env.reset(seed=int(rng.integers(2**31)))
        action = np.zeros(3, np.float32)
        for step in range(cfg.max_episode_steps):
            if step % cfg.hold_steps == 0:
                brake = rng.random() < cfg.brake_p
                action = np.array([0.0, 0.0, 1.0] if brake else [rng.uniform(-1, 1), rng.uniform(0, 1), 0.0], np.float32)
            states.append((*to_right_handed(info["privileged"]["ego_pose"]), float(obs["speed"])))
            controls.append(action)
            episodes.append(ep)
            obs, _r, terminated, truncated, info = env.step(action)
            if any(e["type"].startswith("collision") for e in info["events"]):
                controls[-1] = np.full(3, np.nan, np.float32)  # the collision response moved the car: not the vehicle model
                break
            if terminated or truncated or len(states) >= cfg.frames:
                break
        states.append((*to_right_handed(info["privileged"]["ego_pose"]), float(obs["speed"])))  # the last state, no control
        controls.append(np.full(3, np.nan, np.float32))
        episodes.append(ep)
        ep += 1
    return {"states": np.array(states, np.float64), "controls": np.array(controls, np.float32), "episode": np.array(episodes)}


def _windows(drives: dict[str, np.ndarray], horizon: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(start states, controls (W, h, 3), target states (W, h, 4)) of every ``horizon``-step window inside an episode."""
    s, c, e = drives["states"], drives["controls"], drives["episode"]
    starts = [i for i in range(len(s) - horizon) if e[i] == e[i + horizon] and np.isfinite(c[i : i + horizon]).all()]
    idx = np.array(starts)[:, None] + np.arange(horizon + 1)[None]
    st = torch.tensor(s[idx], dtype=torch.float64)
    return st[:, 0], torch.tensor(c[idx[:, :-1]], dtype=torch.float64), st[:, 1:]


def ego_rollout_loss(model: EgoModel, start: torch.Tensor, controls: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """WOR's stage-0 loss: mean L1 of x, y plus mean L1 of (cos, sin) yaw over the rollout."""
    state, preds = start, []
    for k in range(controls.shape[1]):
        state = model.step(state, controls[:, k])
        preds.append(state)
    pred = torch.stack(preds, 1)
    pos = (pred[..., :2] - target[..., :2]).abs().mean()
    yaw = (torch.stack([pred[..., 2].cos(), pred[..., 2].sin()], -1) - torch.stack([target[..., 2].cos(), target[..., 2].sin()], -1)).abs().mean()
    return pos + yaw


def fit_ego_model(drives: dict[str, np.ndarray], cfg: EgoFitConfig, init: EgoModelConfig | None = None) -> tuple[EgoModelConfig, dict[str, Any]]:
    """Fit the ego model to random drives; returns the fitted config and the fit's record (loss
    before/after, and the simulator's true parameters for comparison)."""
    start, controls, target = _windows(drives, cfg.horizon)
    model = EgoModel(init or EgoModelConfig(), learnable=True).double()
    opt = torch.optim.LBFGS(model.parameters(), lr=cfg.lr, max_iter=cfg.iterations, line_search_fn="strong_wolfe")
    with torch.no_grad():
        before = float(ego_rollout_loss(model, start, controls, target))

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = ego_rollout_loss(model, start, controls, target)
        loss.backward()
        return loss

    opt.step(closure)
    fitted = model.config()
    true = true_ego_model()
    with torch.no_grad():
        after = float(ego_rollout_loss(model, start, controls, target))
        true_loss = float(ego_rollout_loss(EgoModel(true).double(), start, controls, target))
    record = {"windows": len(start), "frames": len(drives["states"]), "loss_before": round(before, 5), "loss_after": round(after, 5),
              "loss_true_model": round(true_loss, 5), "fitted": {n: getattr(fitted, n) for n in EGO_PARAMS},
              "simulator": {n: getattr(true, n) for n in EGO_PARAMS}}
    return fitted, record


# ---------------------------------------------------------------------- stage 1: replay on rails
@dataclass
class LoggedEpisode:
    """What the backup needs of every policy frame of one replayed episode (right-handed world frame)."""

    ego: np.ndarray  # (N, 4) x, y, yaw, speed
    actors: list[np.ndarray]  # per frame (M, 5): x, y, yaw, length, width of vehicles, pedestrians, obstacles
    route: np.ndarray  # (P, 2) route centre line
    route_arc: np.ndarray  # (P,) arc length, m
    route_yaw: np.ndarray  # (P,)
    route_junction: np.ndarray  # (P,) bool
    progress: np.ndarray  # (N,) route metres passed
    line_arc: np.ndarray  # (J,) arc of each controlled stop line on the route
    line_kind: list[str]  # (J,) "signal" or "stop"
    line_blocked: np.ndarray  # (N, J) bool: red light, or a stop the logged ego has not yet made


def replay_episode(suite: str, route_id: str, seed: int, noise: float, traffic: dict[str, Any] | None, frames: int,
                   check_speed: np.ndarray | None = None, every: int = 2, driver: str | None = None,
                   sensors: dict[str, Any] | None = None) -> LoggedEpisode:
    """Drive an episode of a collection again for ``frames`` policy frames and log it: the noisy
    expert's (no rendering), or with ``driver`` (a DAgger round's learner, the zoo name or weights
    its collection recorded) that learner's, on the collection's ``sensors``. ``check_speed`` (the
    shard's logged speeds, one per ``every`` policy frames) must be reproduced, else a RuntimeError:
    the log is replayed only where the simulator (and the learner) reproduce it."""
    from robustdrive.bench.episode import worker_policy
    from robustdrive.bench.rollout import Rollout
    from robustdrive.sim.actors import LightState
    from robustdrive.sim.env import TownEnv
    from robustdrive.training.collect import shard_env_config

    if driver is None:
        config = {"suite": suite, "route": route_id, "render_sensors": False, "traffic": traffic, "expert": {"steer_noise": noise}}
    else:  # a learner drives on the camera: as its collection drove it
        config = {**shard_env_config(suite, route_id, sensors, traffic, 0.0), "labels": False}
    env = TownEnv(config=config)
    rollout = Rollout(worker_policy(driver or "expert"), 1)
    slot = rollout.start(0, env, seed)
    w = env.world
    path = w.path
    lines = [(a, kind) for a, kind, _c in path.junction_passages() if kind in ("signal", "stop")]
    line_arc = np.array([path.accum[path.index_of_lane_end(a)] for a, _k in lines], np.float64)
    ego, actors, progress, blocked = [], [], [], []
    for i in range(frames):
        ego.append((*to_right_handed(slot.info["privileged"]["ego_pose"]), float(slot.obs["speed"])))
        progress.append(w.progress_m)
        parts = [np.column_stack([w.traffic.vehicles.xy[:, 0], -w.traffic.vehicles.xy[:, 1], -w.traffic.vehicles.heading,
                                  w.traffic.vehicles.length, w.traffic.vehicles.width])]
        walk = w.walkers
        if len(walk.xy):
            parts.append(np.column_stack([walk.xy[:, 0], -walk.xy[:, 1], -walk.heading, np.full(len(walk.xy), walk.LENGTH),
                                          np.full(len(walk.xy), walk.WIDTH)]))
        for p in w.scripted_props:
            parts.append(np.array([[p.xy[0], -p.xy[1], -p.yaw, p.length, p.width]]))
        actors.append(np.concatenate(parts).astype(np.float64))
        blocked.append([w.signals.lane_light_state(a, w.time) == LightState.RED if kind == "signal" else w.ego_stopped_at != a
                        for a, kind in lines])
        if i == frames - 1:
            break
        rollout.step()
        if slot.error is not None:
            raise RuntimeError(f"the replay of {route_id} (seed {seed}) crashed:\n{slot.error}")
        if slot.done:
            break
    ego_arr = np.array(ego)
    if check_speed is not None:
        replayed = ego_arr[::every, 3][: len(check_speed)]
        if len(replayed) < len(check_speed) or not np.allclose(replayed, check_speed, atol=1e-4):
            raise RuntimeError(f"the replay of {route_id} (seed {seed}) does not reproduce its logged speeds; the simulator "
                               "(or the driver's numerics: another kind of CPU) changed since the data was collected: recollect it")
    return LoggedEpisode(ego_arr, actors, np.column_stack([path.points[:, 0], -path.points[:, 1]]), np.asarray(path.accum),
                         -np.asarray(path.headings), np.asarray(path.is_junction), np.array(progress), line_arc,
                         [k for _a, k in lines], np.array(blocked, bool).reshape(len(ego), len(lines)))


# ---------------------------------------------------------------------- stage 2: the backup
@dataclass(frozen=True)
class RailsConfig:
    """The state grid, horizon and reward of the backup (WOR's terms on our simulator)."""

    cell_m: float = 1.0  # x, y cell size, m
    x_range_m: tuple[float, float] = (-2.0, 18.0)  # ego-frame x extent of the grid, m
    y_range_m: tuple[float, float] = (-6.0, 6.0)  # ego-frame y extent, m
    yaw_bins_deg: tuple[float, ...] = (-60.0, -30.0, 0.0, 30.0, 60.0)  # evenly spaced (WOR: 5 over +-95)
    step_s: float = 0.5  # one backup step (an action is held this long)
    horizon: int = 4  # backup steps (T x step_s = 2 s ahead)
    lane_sigma_m: float = 1.0  # width of the lane-centre reward
    lane_yaw_sigma_rad: float = 0.5  # its fall-off with the heading error
    lane_reward: float = 1.0  # at the centre line, lane heading and target speed
    target_speed_mps: float = 6.0  # the speed the lane reward peaks at (the expert's cruise)
    target_speed_junction_mps: float = 5.0  # ... inside junctions
    corridor_m: float = 3.0  # cells farther from the route's centre line are off the road
    offroad_penalty: float = 1.0
    collision_penalty: float = 2.0  # the ego's box overlapping an actor's (inflated by margin_m)
    light_penalty: float = 2.0  # crossing a red light's stop line
    stop_penalty: float = 2.0  # crossing a stop line before having stopped there
    stop_reward: float = 0.2  # standing in a stop sign's zone while the stop is pending
    stop_zone_m: float = 6.0  # that zone before the line (robustdrive.sim.actors.StopSign.zone_m)
    wait_reward: float = 0.1  # standing still short of a hazard (WOR's +0.1 at zero speed)
    wait_distance_m: float = 8.0  # how far short of it
    stand_speed_mps: float = 1.0  # speeds below this count as standing (the reward fades linearly)
    margin_m: float = 0.35  # actor boxes are inflated by this for the collision test

    @property
    def xs(self) -> np.ndarray:
        return np.arange(self.x_range_m[0] + self.cell_m / 2, self.x_range_m[1], self.cell_m)

    @property
    def ys(self) -> np.ndarray:
        return np.arange(self.y_range_m[0] + self.cell_m / 2, self.y_range_m[1], self.cell_m)

    @property
    def yaws(self) -> np.ndarray:
        return np.radians(np.array(self.yaw_bins_deg))


def _axis_coord(values: torch.Tensor, centres: np.ndarray) -> torch.Tensor:
    """``values`` in grid_sample's normalised coordinate (align_corners: -1, 1 at the end centres) of an evenly spaced axis."""
    if len(centres) == 1:
        return torch.zeros_like(values)
    return 2 * (values - float(centres[0])) / float(centres[-1] - centres[0]) - 1


def transitions(ego: EgoModel, controls: np.ndarray, speed_bins: Sequence[float], step_s: float) -> torch.Tensor:
    """(S, A, 4): dx, dy, dyaw, v' of the ego model from (0, 0, 0, v_i) holding action a for ``step_s``."""
    v = torch.tensor(list(speed_bins), dtype=torch.float32)
    s, a = len(v), len(controls)
    start = torch.zeros(s, a, 4)
    start[..., 3] = v[:, None]
    with torch.no_grad():
        return ego.float().step(start, torch.from_numpy(controls)[None].expand(s, a, 3).float(), step_s)


class RailsGrid:
    """The backup's sampling geometry, built once: for every grid state and action, where the ego
    model takes it (normalised grid_sample coordinates) and the speed-bin interpolation weights."""

    def __init__(self, cfg: RailsConfig, speed_bins: Sequence[float], trans: torch.Tensor):
        self.cfg = cfg
        self.speed_bins = np.asarray(speed_bins, np.float64)
        xs, ys, yaws = cfg.xs, cfg.ys, cfg.yaws
        self.shape = (len(self.speed_bins), len(yaws), len(xs), len(ys))  # S, Y, H (x), W (y)
        s_n, y_n, h_n, w_n = self.shape
        a_n = trans.shape[1]
        self.n_actions = a_n
        dx, dy, dyaw, v_next = (trans[..., i].float() for i in range(4))  # (S, A)
        yaw = torch.tensor(yaws, dtype=torch.float32)
        c, s = yaw.cos()[None, :, None], yaw.sin()[None, :, None]  # (1, Y, 1)
        sdx, sdy = dx[:, None, :], dy[:, None, :]  # (S, 1, A)
        ddx, ddy = c * sdx - s * sdy, s * sdx + c * sdy  # (S, Y, A)
        yaw_next = yaw[None, :, None] + dyaw[:, None, :]
        gx = torch.tensor(xs, dtype=torch.float32)[None, None, None, :, None] + ddx[..., None, None]  # (S, Y, A, H, 1)
        gy = torch.tensor(ys, dtype=torch.float32)[None, None, None, None, :] + ddy[..., None, None]  # (S, Y, A, 1, W)
        gx, gy = gx.expand(s_n, y_n, a_n, h_n, w_n), gy.expand(s_n, y_n, a_n, h_n, w_n)
        gz = yaw_next[..., None, None].expand(s_n, y_n, a_n, h_n, w_n)
        grid = torch.stack([_axis_coord(gy, ys), _axis_coord(gx, xs), _axis_coord(gz, yaws)], -1).reshape(s_n * y_n * a_n, h_n, w_n, 3)
        lo, frac = self._speed_interp(v_next)  # (S, A): the next speed's lower bin and the weight of the one above
        self.groups = self._groups(grid, lo.repeat_interleave(y_n, dim=0), frac.repeat_interleave(y_n, dim=0))
        # the ego's logged pose (x = y = yaw = 0) at every speed bin: one sample per (speed, action)
        g0 = torch.stack([_axis_coord(dy, ys), _axis_coord(dx, xs), _axis_coord(dyaw, yaws)], -1).reshape(s_n * a_n, 1, 1, 3)
        self.groups0 = self._groups(g0, lo, frac)

    def _speed_interp(self, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        bins = torch.tensor(self.speed_bins, dtype=torch.float32)
        if len(bins) == 1:
            return torch.zeros_like(v, dtype=torch.long), torch.zeros_like(v)
        vc = v.clamp(float(bins[0]), float(bins[-1]))
        hi = torch.searchsorted(bins, vc.contiguous(), right=True).clamp(1, len(bins) - 1)
        return hi - 1, (vc - bins[hi - 1]) / (bins[hi] - bins[hi - 1])

    def _groups(self, grid: torch.Tensor, lo: torch.Tensor, frac: torch.Tensor) -> list[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]]:
        """The sample points (rows x actions, row-major) grouped by the lower speed bin they land in:
        (bin, point indices, their grid, their upper-bin weight), so each group samples two speed channels, not all."""
        lo, frac = lo.reshape(-1), frac.reshape(-1)
        out = []
        for b in torch.unique(lo).tolist():
            idx = torch.where(lo == b)[0]
            out.append((b, idx, grid[idx], frac[idx]))
        return out

    def _sample(self, u: torch.Tensor, groups: Sequence[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]], n_rows: int) -> torch.Tensor:
        """Values of ``u`` (N, S, Y, H, W) at the groups' points, interpolated over x, y, yaw
        (grid_sample) and between the two speed bins around the next speed: (N, n_rows, A, h, w)."""
        n, s_n = u.shape[:2]
        h, w = groups[0][2].shape[1:3]
        out = u.new_zeros(n, n_rows * self.n_actions, h, w)
        for b, idx, grid, frac in groups:
            pair = u[:, b : b + 2] if s_n > 1 else u[:, :1].expand(n, 2, *u.shape[2:])
            sampled = F.grid_sample(pair, grid[None].expand(n, *grid.shape), mode="bilinear", padding_mode="border", align_corners=True)
            f = frac[None, :, None, None]
            out[:, idx] = sampled[:, 0] * (1 - f) + sampled[:, 1] * f
        return out.reshape(n, n_rows, self.n_actions, h, w)

    def backup(self, arrival: Sequence[torch.Tensor], free: Sequence[torch.Tensor], penalty: Sequence[torch.Tensor]) -> torch.Tensor:
        """Q_0 (N, S, A) at the logged pose, from the per-step maps k = 1..T: ``arrival[k-1]`` the
        reward R_k (N, S, Y, H, W) of arriving in a state, ``free[k-1]`` (N, H, W) where the ego may
        be, ``penalty[k-1]`` (N, H, W) the (negative) value of a cell that is not free."""
        s_n, y_n, h_n, w_n = self.shape
        value = torch.zeros_like(arrival[0])
        for k in range(len(arrival), 0, -1):
            ok = free[k - 1][:, None, None]
            u = torch.where(ok, arrival[k - 1] + value, penalty[k - 1][:, None, None].expand_as(value))
            if k == 1:
                return self._sample(u, self.groups0, s_n)[..., 0, 0]
            q = self._sample(u, self.groups, s_n * y_n)  # (N, S*Y, A, H, W)
            value = q.max(dim=2).values.reshape(-1, s_n, y_n, h_n, w_n)
        raise ValueError("the backup needs at least one step")


def _in_boxes(points: np.ndarray, boxes: np.ndarray, margin: float) -> np.ndarray:
    """(P,) whether each point (P, 2) lies in any box (M, 5: x, y, yaw, length, width) inflated by ``margin``."""
    if not len(boxes):
        return np.zeros(len(points), bool)
    d = points[:, None, :] - boxes[None, :, :2]
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    u = d[..., 0] * c + d[..., 1] * s
    v = -d[..., 0] * s + d[..., 1] * c
    return ((np.abs(u) <= boxes[:, 3] / 2 + margin) & (np.abs(v) <= boxes[:, 4] / 2 + margin)).any(axis=1)


def _ego_footprint() -> np.ndarray:
    """Sample points (15, 2) of the ego's box, ego frame: spaced so that an inflated pedestrian cannot slip between them."""
    return np.array([(x, y) for x in np.linspace(-EGO_LENGTH_M / 2, EGO_LENGTH_M / 2, 5) for y in (-EGO_WIDTH_M / 2, 0.0, EGO_WIDTH_M / 2)])


def reward_maps(ep: LoggedEpisode, t: int, cfg: RailsConfig, speed_bins: Sequence[float], step_frames: int
                ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """The arrival reward (S, Y, H, W), free mask (H, W) and penalty (H, W) of steps k = 1..T of frame
    ``t`` of a logged episode, on the grid of the ego frame at t; the actors and lights of step k
    are the log's at frame t + k * ``step_frames``."""
    x0, y0, yaw0, _v = ep.ego[t]
    c0, s0 = np.cos(yaw0), np.sin(yaw0)
    xs, ys = cfg.xs, cfg.ys
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    cells = np.stack([gx, gy], -1).reshape(-1, 2)  # ego frame of t
    world = np.column_stack([x0 + c0 * cells[:, 0] - s0 * cells[:, 1], y0 + s0 * cells[:, 0] + c0 * cells[:, 1]])
    near = np.where((ep.route_arc >= ep.progress[t] - 15.0) & (ep.route_arc <= ep.progress[t] + 45.0))[0]
    d = np.linalg.norm(world[:, None] - ep.route[near][None], axis=-1)
    j = near[d.argmin(1)]
    dist = d.min(1)
    arc = ep.route_arc[j]
    lane_yaw = (ep.route_yaw[j] - yaw0 + np.pi) % (2 * np.pi) - np.pi
    target = np.where(ep.route_junction[j], cfg.target_speed_junction_mps, cfg.target_speed_mps)
    corridor = dist <= cfg.corridor_m
    speeds = np.asarray(speed_bins, np.float64)
    yaws = cfg.yaws
    dyaw = (yaws[:, None] - lane_yaw[None] + np.pi) % (2 * np.pi) - np.pi  # (Y, cells)
    lane = cfg.lane_reward * np.exp(-((dist / cfg.lane_sigma_m) ** 2))[None] * np.exp(-((dyaw / cfg.lane_yaw_sigma_rad) ** 2))  # (Y, cells)
    speed_score = np.clip(1 - np.abs(speeds[:, None] - target[None]) / target[None], 0, 1)  # (S, cells)
    base = speed_score[:, None] * lane[None]  # (S, Y, cells)
    standing = np.clip(1 - speeds / cfg.stand_speed_mps, 0, 1)[:, None, None]  # (S, 1, 1)
    foot = _ego_footprint()
    # footprint points of an ego centred on each cell, heading along the frame-t x axis (the ego's heading over the short horizon)
    foot_world = world[:, None, :] + np.stack([c0 * foot[:, 0] - s0 * foot[:, 1], s0 * foot[:, 0] + c0 * foot[:, 1]], -1)[None]
    h_n, w_n = len(xs), len(ys)
    in_lane = corridor & (dist <= 1.5)
    arrivals, frees, penalties = [], [], []
    last = len(ep.ego) - 1
    reach = np.hypot(cfg.x_range_m[1] - cfg.x_range_m[0], cfg.y_range_m[1] - cfg.y_range_m[0]) + EGO_LENGTH_M + 10.0
    for k in range(1, cfg.horizon + 1):
        f = min(t + k * step_frames, last)
        actors = ep.actors[f][np.hypot(ep.actors[f][:, 0] - x0, ep.actors[f][:, 1] - y0) < reach]
        hit = _in_boxes(foot_world.reshape(-1, 2), actors, cfg.margin_m).reshape(len(cells), -1).any(axis=1)
        line_hit = np.zeros(len(cells), bool)
        is_light = np.zeros(len(cells), bool)
        stop_zone = np.zeros(len(cells), bool)
        for a_line, kind, blocked in zip(ep.line_arc, ep.line_kind, ep.line_blocked[f]):
            if not blocked or a_line - EGO_LENGTH_M / 2 <= ep.progress[t]:  # a line the logged ego is already over is no hazard
                continue
            band = corridor & (arc >= a_line - EGO_LENGTH_M / 2) & (arc <= a_line + 3.0)
            line_hit |= band
            if kind == "signal":
                is_light |= band
            else:
                stop_zone |= corridor & (arc >= a_line - EGO_LENGTH_M / 2 - cfg.stop_zone_m) & (arc < a_line - EGO_LENGTH_M / 2)
        free = corridor & ~hit & ~line_hit
        penalty = np.where(hit, -cfg.collision_penalty,
                           np.where(is_light, -cfg.light_penalty, np.where(line_hit, -cfg.stop_penalty, -cfg.offroad_penalty)))
        hazard_arcs = np.append(np.sort(arc[in_lane & (hit | line_hit)]), np.inf)
        ahead = hazard_arcs[np.searchsorted(hazard_arcs, arc, side="right")] - arc  # to the next hazard along the route
        short_of = corridor & (ahead <= cfg.wait_distance_m)
        bonus = cfg.wait_reward * short_of + cfg.stop_reward * stop_zone  # (cells,)
        arrival = base + standing * bonus[None, None]
        arrivals.append(arrival.reshape(len(speeds), len(yaws), h_n, w_n).astype(np.float32))
        frees.append(free.reshape(h_n, w_n))
        penalties.append(penalty.reshape(h_n, w_n).astype(np.float32))
    return arrivals, frees, penalties


def label_episode(ep: LoggedEpisode, frames: Sequence[int], grid: RailsGrid, speed_bins: Sequence[float], step_frames: int,
                  batch: int = 32) -> np.ndarray:
    """Q_0 (len(frames), S, A) of the given policy frames of a logged episode."""
    out = []
    for i in range(0, len(frames), batch):
        maps = [reward_maps(ep, t, grid.cfg, speed_bins, step_frames) for t in frames[i : i + batch]]
        arrival = [torch.from_numpy(np.stack([m[0][k] for m in maps])) for k in range(grid.cfg.horizon)]
        free = [torch.from_numpy(np.stack([m[1][k] for m in maps])) for k in range(grid.cfg.horizon)]
        penalty = [torch.from_numpy(np.stack([m[2][k] for m in maps])) for k in range(grid.cfg.horizon)]
        with torch.no_grad():
            out.append(grid.backup(arrival, free, penalty).numpy())
    return np.concatenate(out) if out else np.zeros((0, len(speed_bins), grid.n_actions), np.float32)


# ---------------------------------------------------------------------- stage 3: distillation
MIRROR_COMMANDS = torch.tensor([0, 2, 1, 3])  # follow, left, right, straight -> their mirror images


def mirror_sample(sample: dict[str, torch.Tensor], steer_values: Sequence[float], n_throttle: int) -> dict[str, torch.Tensor]:
    """A training sample mirrored left-right: the camera and the BEV flipped across the ego's x axis,
    every lateral coordinate, heading and steer negated, left and right commands swapped, and the
    action values' steer index reversed (the steer values must be symmetric). The backup's reward
    is symmetric, so the mirrored values are those of the mirrored scene."""
    if list(steer_values) != [-s for s in reversed(steer_values)]:
        raise ValueError(f"mirroring needs symmetric steer values, got {tuple(steer_values)}")
    out = dict(sample)
    for key in ("rgb", "lidar_bev", "seg_front", "seg_bev", "depth_front"):
        if key in out:
            out[key] = out[key].flip(-1)
    lateral = torch.tensor([1.0, -1.0])
    for key in ("target_point", "waypoints", "expert_waypoints"):
        out[key] = out[key] * lateral
    out["headings"] = -out["headings"]
    out["prev_control"] = out["prev_control"] * torch.tensor([-1.0, 1.0, 1.0])
    out["command"] = out["command"][MIRROR_COMMANDS]
    boxes = out["boxes"].clone()
    boxes[:, 2], boxes[:, 3] = -boxes[:, 2], -boxes[:, 3]
    out["boxes"] = boxes
    if "box_futures" in out:
        out["box_futures"] = out["box_futures"] * lateral
    q = out["q_values"]
    drive = q[..., :-1].reshape(*q.shape[:-1], len(steer_values), n_throttle).flip(-2).flatten(-2)
    out["q_values"] = torch.cat([drive, q[..., -1:]], dim=-1)
    return out


class QLabelledDataset(DrivingDataset):
    """A :class:`DrivingDataset` whose samples carry ``q_values`` (S, A) from a labels directory
    (one ``<shard>.npy`` per shard, aligned with its frames). With ``mirror`` (training) each
    sample is mirrored left-right with probability 1/2 (:func:`mirror_sample`; torch's global
    generator, so a seeded run is reproducible): the data hold more left than right turns, and the
    mirror takes that bias out of the policy."""

    def __init__(self, root: str | Path | Sequence[str | Path], labels: str | Path | Sequence[str | Path], split: str = "train",
                 mirror: WORConfig | None = None, **kwargs: Any):
        super().__init__(root, split, **kwargs)
        label_dirs = [Path(labels)] if isinstance(labels, (str, Path)) else [Path(d) for d in labels]
        if len(label_dirs) != len(self.roots):
            raise ValueError(f"{len(self.roots)} data directories need as many label directories, got {len(label_dirs)}")
        of_root = dict(zip(self.roots, label_dirs))
        self.q = np.concatenate([np.load(of_root[s["root"]] / f"{Path(s['file']).stem}.npy")[: s["frames"]] for s in self.shards])
        if len(self.q) != len(self):
            raise DataDirError(f"{labels} holds {len(self.q)} action-value labels for {len(self)} frames; relabel")
        self.mirror = mirror

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        sample = super().__getitem__(index)
        sample["q_values"] = torch.from_numpy(self.q[index % len(self)].astype(np.float32))
        if self.mirror is not None and bool(torch.rand(()) < 0.5):
            sample = mirror_sample(sample, self.mirror.actions.steer, len(self.mirror.actions.throttle))
        return sample


@dataclass(frozen=True)
class WORTrainConfig:
    """The whole WOR recipe: ego fit, labels, distillation."""

    data: str  # a collected data directory (robustdrive collect)
    out: str = "models"  # where the weights and card go
    labels: str | None = None  # where the action-value labels go (default: <data>/wor_q)
    extra_data: tuple[str, ...] = ()  # more data directories (DAgger rounds), each labelled into its own <dir>/wor_q
    epochs: int = 6
    batch: int = 32
    lr: float = 1e-3
    seed: int = 0
    threads: int = 1
    mirror: bool = True  # mirror half the training samples left-right (QLabelledDataset)
    ego: EgoFitConfig = field(default_factory=EgoFitConfig)
    rails: RailsConfig = field(default_factory=RailsConfig)


def label_data(data: str | Path, labels: str | Path, policy_cfg: WORConfig, rails: RailsConfig, ego: EgoModelConfig,
               progress: bool = True) -> dict[str, Any]:
    """Replay every shard of ``data`` on rails and write its action values to ``labels``; a shard whose
    labels exist for the same inputs is skipped. Returns the labelling record."""
    manifest = read_manifest(Path(data))
    identity = manifest["identity"]
    labels = Path(labels)
    labels.mkdir(parents=True, exist_ok=True)
    key = config_hash({"data": manifest["data_hash"], "rails": dataclasses.asdict(rails), "ego": dataclasses.asdict(ego),
                       "speeds": list(policy_cfg.speed_bins_mps), "actions": dataclasses.asdict(policy_cfg.actions)})
    stamp = labels / "labels.json"
    done = json.loads(stamp.read_text()) if stamp.exists() else {}
    if done.get("key") != key:
        done = {"key": key, "shards": {}, "time_s": 0.0}
    driver = identity.get("driver")  # a DAgger round: its learner drove, and drives the replay
    if driver is not None:
        from robustdrive.models.zoo import file_sha256
        from robustdrive.training.collect import driver_weights

        if file_sha256(driver_weights(driver)) != identity["driver_sha256"]:
            raise DataDirError(f"{data} was driven by {driver} with other weights than it has now; its replay would be another "
                               "drive: label it with those weights, or collect the round again")
    controls = policy_cfg.actions.controls()
    step_frames = round(rails.step_s * 10)  # policy frames per backup step (10 Hz)
    grid = RailsGrid(rails, policy_cfg.speed_bins_mps, transitions(EgoModel(ego), controls, policy_cfg.speed_bins_mps, rails.step_s))
    every = int(identity["every"])
    t0 = time.perf_counter()
    for n, s in enumerate(manifest["shards"]):
        stem = Path(s["file"]).stem
        if stem in done["shards"] and (labels / f"{stem}.npy").is_file():
            continue
        arrays, meta = read_shard(Path(data) / s["file"], identity["sensors"])
        frames = int(s["frames"])
        ep = replay_episode(identity["suite"], s["route_id"], int(s["episode_seed"]), float(identity["noise"]), identity["traffic"],
                            (frames - 1) * every + step_frames * rails.horizon + 1, arrays["speed"][:frames], every,
                            driver=driver, sensors=identity["sensors"])
        q = label_episode(ep, [k * every for k in range(frames)], grid, policy_cfg.speed_bins_mps, step_frames)
        np.save(labels / f"{stem}.npy", q.astype(np.float32))
        done["shards"][stem] = frames
        if progress:
            print(f"labelled {stem}: {frames} frames ({n + 1}/{len(manifest['shards'])}, {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    done["time_s"] = round(done["time_s"] + time.perf_counter() - t0, 2)
    stamp.write_text(strict_json(done, indent=1) + "\n")
    return {"dir": str(labels), "key": key, "frames": int(sum(done["shards"].values())), "time_s": done["time_s"]}


def train_wor(cfg: WORTrainConfig, progress: bool = True, command: str | None = None) -> dict[str, Any]:
    """Run the three stages and write ``<out>/wor.safetensors`` and its card (with a ``rails``
    record: the ego fit against the simulator's model, the labelling, their times)."""
    from robustdrive.models import create_model
    from robustdrive.models.zoo import write_card
    from robustdrive.training.trainer import TrainConfig, train_datasets

    torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    drives = random_drives(cfg.ego)
    ego, fit = fit_ego_model(drives, cfg.ego)
    fit["time_s"] = round(time.perf_counter() - t0, 2)
    if progress:
        print(f"ego model fitted in {fit['time_s']} s: {json.dumps(fit['fitted'])}", file=sys.stderr)
    overrides = {"ego": dataclasses.asdict(ego)}
    policy_cfg = create_model("wor", **overrides).config
    data = [cfg.data, *cfg.extra_data]
    labels = [cfg.labels or str(Path(cfg.data) / "wor_q"), *(str(Path(d) / "wor_q") for d in cfg.extra_data)]
    records = [label_data(d, q, policy_cfg, cfg.rails, ego, progress) for d, q in zip(data, labels)]
    labelling = {**records[0], "frames": sum(r["frames"] for r in records), "time_s": round(sum(r["time_s"] for r in records), 2),
                 "dirs": records}
    tcfg = TrainConfig(model="wor", data=cfg.data, extra_data=cfg.extra_data, epochs=cfg.epochs, batch=cfg.batch, lr=cfg.lr,
                       seed=cfg.seed, out=cfg.out, threads=cfg.threads)
    train_ds = QLabelledDataset(data, labels, "train", mirror=policy_cfg if cfg.mirror else None, val_fraction=tcfg.val_fraction,
                                split_seed=tcfg.split_seed)
    val_ds = QLabelledDataset(data, labels, "val", val_fraction=tcfg.val_fraction, split_seed=tcfg.split_seed)
    result = train_datasets(tcfg, train_ds, val_ds, model_fn=lambda name: create_model(name, **overrides), progress=progress,
                            command=command)
    card = result.card
    card["rails"] = {"ego_fit": fit, "ego_fit_config": dataclasses.asdict(cfg.ego), "labels": labelling, "mirror": cfg.mirror,
                     "rails_config": dataclasses.asdict(cfg.rails),
                     "total_time_s": round(fit["time_s"] + labelling["time_s"] + card["training"]["time_s"], 2)}
    write_card(result.card_path, card)
    return card


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m robustdrive.training.rails", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="collected data directory (robustdrive collect)")
    p.add_argument("--out", default="models", help="directory of wor.safetensors and its card")
    p.add_argument("--labels", default=None, help="action-value labels directory (default: DATA/wor_q)")
    p.add_argument("--extra", action="append", default=[], help="another data directory (a DAgger round), labelled into DIR/wor_q; repeatable")
    p.add_argument("--epochs", type=int, default=WORTrainConfig.epochs)
    p.add_argument("--batch", type=int, default=WORTrainConfig.batch)
    p.add_argument("--lr", type=float, default=WORTrainConfig.lr)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-mirror", action="store_true", help="do not mirror training samples left-right")
    p.add_argument("--ego-frames", type=int, default=EgoFitConfig.frames, help="policy frames of random driving for the ego model")
    a = p.parse_args(argv)
    cfg = WORTrainConfig(a.data, a.out, a.labels, tuple(a.extra), a.epochs, a.batch, a.lr, a.seed, a.threads, not a.no_mirror,
                         EgoFitConfig(frames=a.ego_frames))
    card = train_wor(cfg, command="python -m robustdrive.training.rails " + " ".join(argv if argv is not None else sys.argv[1:]))
    print(json.dumps({"validation": card["validation"], "rails": card["rails"]["ego_fit"]["fitted"],
                      "total_time_s": card["rails"]["total_time_s"]}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
