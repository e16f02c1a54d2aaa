"""Controllers: waypoints (and heads) -> ``[steer, throttle, brake]``, one fresh instance per episode.

* :class:`PIDController` is TransFuser's lateral/longitudinal PID pair (models.md §2.4), with the
  parameter sets of TransFuser (cvpr2021), LateFusion, TransFuser+ (2022) and P-CSG as presets of
  :class:`PIDConfig`, and the TransFuser+/P-CSG creep rule (§1.7).
* :class:`SafetyController` is InterFuser's safety controller (§3.4): objects decoded from the
  predicted density map are swept forward in time, the ego box is walked along the predicted path
  to find the free distance, which caps the speed; red lights and stop signs come from the
  traffic-state heads.
* :class:`LAVController` is LAV's (reference/lav_wor.md §1, inference): a PID on the plan (aim at
  one waypoint, target speed from the mean waypoint spacing) with LAV's gains, a full brake when
  the camera's brake classifier fires or when a forecast of a detected vehicle comes within 2 m of
  the ego's plan at the same time, a throttle cut above 35 km/h, and LAV v2's forced move (1 s
  of throttle after 30 s standing).

Frames and signs (DESIGN §2): waypoints in the ego frame (x forward, y left, metres, 0.5 s apart);
steer in [-1, 1] positive LEFT, throttle and brake in [0, 1]. TransFuser's steering angle
``deg(pi/2 - atan2(aim_y', aim_x')) / 90`` in its flipped frame is ``deg(atan2(y, x)) / 90`` here,
positive to the left. Windows and timers are counted in policy steps (10 Hz by default); the time
constants of the sources are given in seconds and converted with the policy period ``dt``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from robustdrive.sim.geometry import box_corners
from robustdrive.sim.sensors import SensorConfig


class PID:
    """TransFuser's PID: the integral is the *mean* of a window of the last ``n`` errors (pre-filled
    with zeros), the derivative the last difference."""

    def __init__(self, kp: float, ki: float, kd: float, n: int):
        self.kp, self.ki, self.kd = kp, ki, kd
        self.window: deque[float] = deque([0.0] * n, maxlen=n)

    def step(self, error: float) -> float:
        self.window.append(float(error))
        if len(self.window) >= 2:
            integral = float(np.mean(self.window))
            derivative = self.window[-1] - self.window[-2]
        else:
            integral = derivative = 0.0
        return self.kp * error + self.ki * integral + self.kd * derivative


def steer_angle(waypoints: np.ndarray, speed: float) -> float:
    """TransFuser's normalised steering angle towards the midpoint of the first two waypoints,
    positive left; 0 at standstill (stops the integral from winding up)."""
    aim = 0.5 * (waypoints[0] + waypoints[1])
    if speed < 0.01:
        return 0.0
    return math.degrees(math.atan2(float(aim[1]), float(aim[0]))) / 90.0


class Controller(ABC):
    """Turns one frame's model outputs into a control; holds the per-episode state."""

    @abstractmethod
    def step(self, out: Mapping[str, np.ndarray], speed: float, lidar_bev: np.ndarray | None = None) -> np.ndarray:
        """``out``: the model outputs of one sample (no batch dim) as numpy; ``speed`` m/s;
        ``lidar_bev`` (2, Hb, Wb) for rules that look at the raw LiDAR. Returns float32
        ``[steer, throttle, brake]``."""


@dataclass(frozen=True)
class PIDConfig:
    """TransFuser's PID pair; the defaults are TransFuser cvpr2021's."""

    turn_kp: float = 1.25  # lateral PID gains on the normalised angle
    turn_ki: float = 0.75
    turn_kd: float = 0.3
    turn_n: int = 40  # lateral integral window, policy steps
    speed_kp: float = 5.0  # longitudinal PID gains on the speed error, per m/s
    speed_ki: float = 0.5
    speed_kd: float = 1.0
    speed_n: int = 40  # longitudinal integral window, policy steps
    max_throttle: float = 0.75  # throttle clip
    brake_speed: float = 0.1  # brake when the desired speed is below this, m/s
    brake_ratio: float = 1.1  # brake when speed / desired speed exceeds this
    clip_delta: float = 0.25  # speed error fed to the PID is clipped to [0, this], m/s
    waypoint_dt: float = 0.5  # waypoint spacing, s: desired speed = ||w1 - w0|| / waypoint_dt
    brake_steer_damping: float = 1.0  # steer factor while braking or creeping (TransFuser+: 0.5)
    creep_after_s: float = 0.0  # creep after standing (speed < 0.1 m/s) this long, s; 0 = never
    creep_for_s: float = 1.5  # creep duration, s
    creep_speed: float = 4.0  # desired speed while creeping, m/s
    creep_red_prob: float = 0.5  # no creeping while the traffic-light head says red above this
    creep_box_x_m: tuple[float, float] = (1.3, 5.3)  # LiDAR safety box while creeping, ego frame forward range, m
    creep_box_half_width_m: float = 1.066  # its lateral half-width, m
    creep_box_min_points: int = 10  # returns above the split height in the box that stop the creep

    @classmethod
    def transfuser(cls) -> PIDConfig:
        """TransFuser cvpr2021: windows 40, brake below 0.1 m/s, no creeping."""
        return cls()

    @classmethod
    def latefusion(cls) -> PIDConfig:
        """TransFuser cvpr2021's LateFusion agent: as TransFuser with brake_speed 0.4 m/s."""
        return cls(brake_speed=0.4)

    @classmethod
    def transfuser_plus(cls) -> PIDConfig:
        """TransFuser+ (2022): windows 20, brake_speed 0.4, steer x0.5 while braking/creeping, creep
        at 4 m/s for 1.5 s after 55 s stopped with a 3 m LiDAR box."""
        return cls(turn_n=20, speed_n=20, brake_speed=0.4, brake_steer_damping=0.5, creep_after_s=55.0, creep_box_x_m=(1.3, 4.3))

    @classmethod
    def pcsg(cls) -> PIDConfig:
        """P-CSG: windows 20 (at its 10 Hz network rate), brake_speed 0.1, creep as TransFuser+ with
        a 4 m LiDAR box, suppressed while its traffic-light head predicts red."""
        return cls(turn_n=20, speed_n=20, creep_after_s=55.0)


class PIDController(Controller):
    """TransFuser's control law (models.md §2.4) plus the optional creep rule (§1.7)."""

    def __init__(self, cfg: PIDConfig | None = None, sensors: SensorConfig | None = None, dt: float = 0.1):
        cfg = cfg or PIDConfig()
        self.cfg, self.sensors, self.dt = cfg, sensors or SensorConfig(), dt
        self.turn = PID(cfg.turn_kp, cfg.turn_ki, cfg.turn_kd, cfg.turn_n)
        self.speed = PID(cfg.speed_kp, cfg.speed_ki, cfg.speed_kd, cfg.speed_n)
        self.stopped_steps = 0
        self.creep_steps = 0
        self.debug: dict[str, float] = {}

    def _creep_box_blocked(self, lidar_bev: np.ndarray | None) -> bool:
        """LiDAR returns above the split height inside the creep safety box."""
        if lidar_bev is None:
            return False
        s, c = self.sensors, self.cfg
        hb, wb = lidar_bev.shape[-2:]
        rows = (s.bev_forward_m - (np.arange(hb) + 0.5) * s.bev_forward_m / hb)
        cols = (s.bev_lateral_m - (np.arange(wb) + 0.5) * 2 * s.bev_lateral_m / wb)
        r = (rows > c.creep_box_x_m[0]) & (rows < c.creep_box_x_m[1])
        k = np.abs(cols) < c.creep_box_half_width_m
        points = float(lidar_bev[1][np.ix_(r, k)].sum()) * s.lidar_clip_count
        return points >= c.creep_box_min_points

    def step(self, out: Mapping[str, np.ndarray], speed: float, lidar_bev: np.ndarray | None = None) -> np.ndarray:
        c = self.cfg
        wp = np.asarray(out["waypoints"], dtype=np.float64)
        speed = float(speed)
        desired = float(np.linalg.norm(wp[1] - wp[0])) / c.waypoint_dt
        creeping = False
        if c.creep_after_s > 0:
            red = float(out.get("p_red", 0.0))
            self.stopped_steps = self.stopped_steps + 1 if speed < 0.1 else 0
            if self.creep_steps == 0 and self.stopped_steps * self.dt > c.creep_after_s and red <= c.creep_red_prob:
                self.creep_steps = max(1, round(c.creep_for_s / self.dt))
                self.stopped_steps = 0
            if self.creep_steps > 0:
                self.creep_steps -= 1
                creeping = not self._creep_box_blocked(lidar_bev)
                desired = c.creep_speed if creeping else 0.0
        steer = float(np.clip(self.turn.step(steer_angle(wp, speed)), -1.0, 1.0))
        brake = desired < c.brake_speed or (desired > 0 and speed / desired > c.brake_ratio)
        delta = float(np.clip(desired - speed, 0.0, c.clip_delta))
        throttle = float(np.clip(self.speed.step(delta), 0.0, c.max_throttle))
        if brake:
            throttle = 0.0
        if brake or creeping:
            steer *= c.brake_steer_damping
        self.debug = {"desired_speed": desired}
        if c.creep_after_s > 0:  # a controller with the creep rule says when it creeps (bench.rollout.CreepMeter)
            self.debug["creeping"] = float(creeping)
        return np.array([steer, throttle, float(brake)], dtype=np.float32)


@dataclass(frozen=True)
class DensityGrid:
    """InterFuser's object density map geometry, ego frame: ``rows`` x ``cols`` cells of ``cell_m``;
    row 0 is the far edge (``x_max_m``), column 0 the left edge (``+cols * cell_m / 2``).

    Channels of a cell (all in [0, 1]): ``p`` (objectness), ``0.5 + dx / cell``, ``0.5 + dy / cell``
    (centre offset from the cell centre), ``yaw / 2 pi`` (ego-frame yaw mod 2 pi), half-length / 3.5 m,
    half-width / 2 m, speed / 8 m/s (InterFuser's scales; its offsets re-centred into [0, 1]).
    """

    rows: int = 8  # cells along x (forward)
    cols: int = 8  # cells along y (lateral)
    cell_m: float = 2.5  # cell size, m (InterFuser: 20 x 20 cells of 1 m)
    x_max_m: float = 18.0  # forward edge of row 0, m (InterFuser 17.5: covers -2 .. 18 m)

    def centres(self) -> np.ndarray:
        """(rows, cols, 2) cell centres, ego frame m."""
        x = self.x_max_m - (np.arange(self.rows) + 0.5) * self.cell_m
        y = self.cols * self.cell_m / 2 - (np.arange(self.cols) + 0.5) * self.cell_m
        return np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1)


HALF_LENGTH_SCALE_M, HALF_WIDTH_SCALE_M, SPEED_SCALE_MPS = 3.5, 2.0, 8.0  # density-map channel scales


def density_peaks(density: np.ndarray, peak_p: float = 0.9, local_p: float = 0.4, near_rows: int = 1,
                  near_penalty: float = 0.1) -> np.ndarray:
    """(rows, cols) bool: the cells of a (rows, cols, 7) density map that hold an object.

    A cell is an object if ``p > peak_p``, or ``p > local_p`` and it is a 3x3 local maximum; the
    ``near_rows`` nearest rows lose ``near_penalty`` of p first (InterFuser's last two 1 m rows).
    """
    p = density[..., 0].astype(np.float64).copy()
    if near_rows > 0:
        p[-near_rows:] -= near_penalty
    padded = np.pad(p, 1, constant_values=-np.inf)
    neigh = np.max(np.stack([padded[1 + i:1 + i + p.shape[0], 1 + j:1 + j + p.shape[1]]
                             for i in (-1, 0, 1) for j in (-1, 0, 1) if (i, j) != (0, 0)]), axis=0)
    return (p > peak_p) | ((p > local_p) & (p >= neigh))


def decode_density(density: np.ndarray, grid: DensityGrid, peak_p: float = 0.9, local_p: float = 0.4,
                   near_rows: int = 1, near_penalty: float = 0.1) -> np.ndarray:
    """Objects of a (rows, cols, 7) density map as rows ``(x, y, yaw, half_length, half_width, speed)``,
    one per cell of :func:`density_peaks`."""
    keep = density_peaks(density, peak_p, local_p, near_rows, near_penalty)
    if not keep.any():
        return np.zeros((0, 6))
    d = density[keep].astype(np.float64)
    centre = grid.centres()[keep]
    x = centre[:, 0] + (d[:, 1] - 0.5) * grid.cell_m
    y = centre[:, 1] + (d[:, 2] - 0.5) * grid.cell_m
    return np.stack([x, y, d[:, 3] * 2 * np.pi, d[:, 4] * HALF_LENGTH_SCALE_M, d[:, 5] * HALF_WIDTH_SCALE_M, d[:, 6] * SPEED_SCALE_MPS], axis=1)


def resample_path(waypoints: np.ndarray, spacing_m: float, length_m: float) -> np.ndarray:
    """Points every ``spacing_m`` along ego -> waypoints, extended straight along the last
    direction (forward if the plan is degenerate) to ``length_m``: (N, 2)."""
    pts = np.concatenate([np.zeros((1, 2)), np.asarray(waypoints, dtype=np.float64)])
    seg = np.diff(pts, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = seg_len > 1e-3
    pts = np.concatenate([pts[:1], pts[1:][keep]])
    seg, seg_len = seg[keep], seg_len[keep]
    direction = seg[-1] / seg_len[-1] if len(seg) else np.array([1.0, 0.0])
    total = float(seg_len.sum())
    if total < length_m:
        pts = np.concatenate([pts, pts[-1:] + direction * (length_m - total)])
        seg_len = np.append(seg_len, length_m - total)
    accum = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = np.arange(0.0, length_m + 1e-9, spacing_m)
    return np.stack([np.interp(s, accum, pts[:, 0]), np.interp(s, accum, pts[:, 1])], axis=1)


@dataclass(frozen=True)
class SafetyConfig:
    """InterFuser's safety controller (models.md §3.4), rescaled where this simulator differs."""

    turn_kp: float = 1.25  # lateral PID gains
    turn_ki: float = 0.75
    turn_kd: float = 0.3
    turn_n: int = 40  # lateral window, policy steps
    speed_kp: float = 5.0  # longitudinal PID gains
    speed_ki: float = 0.5
    speed_kd: float = 1.0
    speed_n: int = 40  # longitudinal window, policy steps
    max_throttle: float = 0.75
    brake_ratio: float = 1.1  # brake when speed exceeds this times the desired speed
    clip_delta: float = 0.35  # speed error clip, m/s
    max_speed: float = 6.0  # m/s; InterFuser 5, raised to the expert's 6 m/s urban cruise speed
    ego_half_extent_m: tuple[float, float] = (2.3, 1.0)  # this simulator's ego (InterFuser: 2.45, 1.0), m
    collision_buffer_m: tuple[float, float] = (2.5, 1.2)  # added to the ego half-extent, m
    box_scale: float = 0.3  # the buffered half-extent is scaled by this: InterFuser's |aim - loc| (see SafetyController)
    detect_threshold: float = 0.04  # overlap fraction of the ego box that counts as a collision
    times_s: tuple[float, ...] = (0.0, 0.5, 0.75, 1.0, 1.5, 2.0)  # object forecast times, s
    margin_m: float = 2.0  # subtracted from every free distance, m
    min_brake_distance_m: float = 3.0  # brake if the free distance now is below max(this, speed * 1 s), m
    path_spacing_m: float = 0.2  # path resampling step, m
    lookahead_m: float = 12.0  # path length walked (free distance of an empty map); InterFuser ||wp[-3]|| ~ 8 m
    box_sample_m: float = 0.25  # spacing of the ego-box overlap samples, m
    canvas_px_per_m: float = 5.0  # resolution of the object raster, px/m
    near_suppress_m: float = 2.0  # density-map rows within this of the grid's near edge lose 0.1 of p (InterFuser's 2 rows of 1 m)
    peak_p: float = 0.9  # a density cell above this is an object ...
    local_p: float = 0.4  # ... and so is one above this that is a 3x3 local maximum (InterFuser's thresholds)
    red_threshold: float = 0.3  # brake when P(red) exceeds this
    stop_threshold: float = 0.4  # stop-sign trigger when P(stop sign) exceeds this (InterFuser: P(no sign) < 0.6)
    stop_hold_speed: float = 0.06  # a stop-sign stop ends below this speed, m/s
    stop_block_m: float = 2.0  # after a stop, the stop-sign head is ignored for this distance, m
    stop_retriggers: int = 3  # further stops allowed while the head keeps seeing the sign
    red_timeout_s: float = 50.0  # P(red) > red_timeout_prob this long (InterFuser 1000 frames at 20 Hz) ...
    red_timeout_prob: float = 0.7
    red_ignore_s: float = 4.0  # ... is then ignored this long (80 frames), s
    unstick_after_s: float = 60.0  # standing (< 0.2 m/s) this long (1200 frames) forces throttle ...
    unstick_for_s: float = 0.6  # ... for this long (12 frames), s
    unstick_throttle: float = 0.8

    def near_rows(self, grid: DensityGrid) -> int:
        """Density-map rows that lose 0.1 of p (those within ``near_suppress_m`` of the near edge)."""
        return max(1, round(self.near_suppress_m / grid.cell_m))


class SafetyController(Controller):
    """InterFuser's safety controller. Needs ``out`` keys ``waypoints`` (T, 2), ``density``
    (rows, cols, 7), ``p_red`` and ``p_stop`` (probabilities).

    The ego box walked along the path is ``(ego_half_extent_m + collision_buffer_m) * box_scale``.
    InterFuser (``interfuser_controller.py``, ``render.py``) orients its box by ``ori = aim - loc``,
    the unnormalised step to the mean of the next two path points, and multiplies the half-extents
    by it: at its 0.2 m path spacing (1/6 m at 1 m route points) ``|ori|`` is 0.25-0.3 m, so its
    4.95 x 2.2 m buffered half-extent is in effect 1.24-1.49 x 0.55-0.66 m. ``box_scale`` 0.3 (the
    value at this port's 0.2 m spacing) reproduces that box; a unit heading (scale 1) gives a
    9.9 x 4.4 m box, wider than the 3.5 m lane, that neighbouring lanes, sidewalks and junction
    corners keep blocking.
    """

    def __init__(self, cfg: SafetyConfig | None = None, grid: DensityGrid | None = None, dt: float = 0.1):
        cfg = cfg or SafetyConfig()
        self.cfg, self.grid, self.dt = cfg, grid or DensityGrid(), dt
        self.turn = PID(cfg.turn_kp, cfg.turn_ki, cfg.turn_kd, cfg.turn_n)
        self.speed = PID(cfg.speed_kp, cfg.speed_ki, cfg.speed_kd, cfg.speed_n)
        hx = (cfg.ego_half_extent_m[0] + cfg.collision_buffer_m[0]) * cfg.box_scale
        hy = (cfg.ego_half_extent_m[1] + cfg.collision_buffer_m[1]) * cfg.box_scale
        gx = np.arange(-hx + cfg.box_sample_m / 2, hx, cfg.box_sample_m)
        gy = np.arange(-hy + cfg.box_sample_m / 2, hy, cfg.box_sample_m)
        self._box = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)  # ego-box samples, box frame
        self.in_stop = False
        self.stop_block = 0.0
        self.stop_triggers_left = 1 + cfg.stop_retriggers
        self.red_steps = 0
        self.red_ignore_steps = 0
        self.stopped_steps = 0
        self.unstick_steps = 0
        self.debug: dict[str, float | str] = {}

    def _steps(self, seconds: float) -> int:
        return max(1, round(seconds / self.dt))

    def free_distances(self, waypoints: np.ndarray, objects: np.ndarray) -> np.ndarray:
        """Free distance along the path (m) at each forecast time: how far the buffered ego box can be
        walked before more than ``detect_threshold`` of it overlaps a forecast object box. The
        objects are rasterised at ``canvas_px_per_m`` (InterFuser's 5 px/m) and the ego box is
        sampled on the raster at every path point."""
        c = self.cfg
        path = resample_path(waypoints, c.path_spacing_m, c.lookahead_m)
        s = np.arange(len(path)) * c.path_spacing_m
        if not len(objects):
            return np.full(len(c.times_s), float(s[-1]))
        ahead = np.diff(path, axis=0, append=path[-1:] + (path[-1:] - path[-2:-1]))
        yaw = np.arctan2(ahead[:, 1], ahead[:, 0])
        cy, sy = np.cos(yaw), np.sin(yaw)
        px = path[:, None, 0] + cy[:, None] * self._box[None, :, 0] - sy[:, None] * self._box[None, :, 1]
        py = path[:, None, 1] + sy[:, None] * self._box[None, :, 0] + cy[:, None] * self._box[None, :, 1]
        res = c.canvas_px_per_m
        x0, y0 = float(px.min()), float(py.max())  # canvas origin: column 0 at x0, row 0 at y0
        shape = (int((y0 - py.min()) * res) + 2, int((px.max() - x0) * res) + 2)
        rows, cols = ((y0 - py) * res).astype(np.int64), ((px - x0) * res).astype(np.int64)
        x, y, oyaw, hl, hw, v = objects.T
        small = 2 * hl < 1.5
        hl, hw = np.where(small, 2 * hl, hl), np.maximum(np.where(small, 2 * hw, hw), 0.2)
        out = []
        for t in c.times_s:
            centre = np.stack([x + t * v * np.cos(oyaw), y + t * v * np.sin(oyaw)], axis=1)
            corners = box_corners(centre, oyaw, 2 * hl, 2 * hw)
            canvas = np.zeros(shape, np.uint8)
            pix = np.stack([(corners[..., 0] - x0) * res, (y0 - corners[..., 1]) * res], axis=-1)
            cv2.fillPoly(canvas, list(np.round(pix).astype(np.int32)), 1)
            hit = np.nonzero(canvas[rows, cols].mean(axis=1) > c.detect_threshold)[0]
            out.append(float(s[hit[0] - 1]) if len(hit) and hit[0] > 0 else (0.0 if len(hit) else float(s[-1])))
        return np.array(out)

    def step(self, out: Mapping[str, np.ndarray], speed: float, lidar_bev: np.ndarray | None = None) -> np.ndarray:
        c = self.cfg
        v = float(speed)
        wp = np.asarray(out["waypoints"], dtype=np.float64)
        objects = decode_density(np.asarray(out["density"]), self.grid, c.peak_p, c.local_p, near_rows=c.near_rows(self.grid))
        d = dict(zip(c.times_s, self.free_distances(wp, objects)))
        d0 = d[0.0]
        d05 = min(d0, d[0.5], d[0.75])
        d1 = min(d05, d[0.75], d[1.5], d[2.0])
        d0, d05, d1 = (max(0.0, x - c.margin_m) for x in (d0, d05, d1))

        red = float(out["p_red"])
        if self.red_ignore_steps > 0:
            self.red_ignore_steps -= 1
            red = 0.01
        else:
            self.red_steps = self.red_steps + 1 if red > c.red_timeout_prob else 0
            if self.red_steps > self._steps(c.red_timeout_s):
                self.red_steps, self.red_ignore_steps, red = 0, self._steps(c.red_ignore_s), 0.01

        p_stop = float(out["p_stop"])
        if p_stop > c.stop_threshold and self.stop_block <= 0.0 and self.stop_triggers_left > 0:
            self.in_stop, self.stop_block = True, c.stop_block_m
            self.stop_triggers_left -= 1
        elif p_stop <= c.stop_threshold and self.stop_block <= 0.0:
            self.stop_triggers_left = 1 + c.stop_retriggers
        self.stop_block = max(0.0, self.stop_block - v * self.dt)
        if self.in_stop and v < c.stop_hold_speed:
            self.in_stop = False

        reason = "free"
        if d0 < max(c.min_brake_distance_m, v):
            brake, desired, reason = True, 0.0, "object"
        else:
            extra = max(0.0, v - 2.5)
            desired = max(0.0, min(4 * d05 - v - extra, c.max_speed, 2 * d1 - 0.5 * v - extra))
            brake = False
        if red > c.red_threshold:
            brake, desired, reason = True, 0.0, "red"
        if self.in_stop:
            brake, desired, reason = True, 0.0, "stop"

        steer = float(np.clip(self.turn.step(steer_angle(wp, v)), -1.0, 1.0))
        throttle = float(np.clip(self.speed.step(float(np.clip(desired - v, 0.0, c.clip_delta))), 0.0, c.max_throttle))
        if v > c.brake_ratio * desired:
            brake = True
        if brake:
            throttle = 0.0

        self.stopped_steps = self.stopped_steps + 1 if v < 0.2 else max(0, self.stopped_steps - 10)
        if self.unstick_steps == 0 and self.stopped_steps > self._steps(c.unstick_after_s):
            self.unstick_steps, self.stopped_steps = self._steps(c.unstick_for_s), 0
        if self.unstick_steps > 0:
            self.unstick_steps -= 1
            throttle, brake, reason = c.unstick_throttle, False, "unstick"
        self.debug = {"d0": d0, "d05": d05, "d1": d1, "desired_speed": desired, "reason": reason}
        return np.array([steer, throttle, float(brake)], dtype=np.float32)



@dataclass(frozen=True)
class LAVControllerConfig:
    """LAV's controller (lav_agent.py, pid.py, config.yaml; reference/lav_wor.md §1). Its windows of
    40 samples at 20 Hz are 2 s, 20 policy steps at 10 Hz; its 10 waypoints 0.25 s apart are 4 at
    0.5 s here, so its aim at waypoint 4 (1.25 s ahead) is waypoint index 1 (1 s)."""

    turn_kp: float = 1.0  # lateral PID gains on the normalised angle (LAV v1: 1.0, 0.5, 0.2)
    turn_ki: float = 0.5
    turn_kd: float = 0.2
    turn_n: int = 20  # lateral integral window, policy steps (2 s)
    speed_kp: float = 5.0  # longitudinal PID gains on the clipped speed error (5.0, 0.5, 1.0)
    speed_ki: float = 0.5
    speed_kd: float = 1.0
    speed_n: int = 20  # longitudinal integral window, policy steps (2 s)
    max_throttle: float = 0.8  # throttle clip
    clip_delta: float = 0.25  # speed error fed to the PID is clipped to [0, this], m/s
    brake_speed: float = 0.8  # brake when the target speed is below this, m/s
    aim_index: int = 1  # waypoint the steering aims at
    waypoint_dt: float = 0.5  # waypoint spacing, s: target speed = mean spacing / this
    brake_prob: float = 0.3  # full brake when the brake classifier's probability exceeds this (v2: 0.1)
    forecast_prob: float = 0.2  # a forecast branch counts when its command probability is at least this
    collide_m: float = 2.0  # full brake when a counted forecast comes this close to the plan at the same time, m
    behind_m: float = 0.5  # vehicles whose forecast starts this far behind the ego centre are ignored, m
    max_speed: float = 35.0 / 3.6  # no throttle above this, m/s (35 km/h)
    force_move_after_s: float = 30.0  # standing (below 0.1 m/s) this long (LAV v2: 600 ticks at 20 Hz) ...
    force_move_for_s: float = 1.0  # ... forces this long (20 ticks) ...
    force_move_throttle: float = 0.4  # ... at least this throttle and no brake


class LAVController(Controller):
    """LAV's control law. Reads ``out`` keys ``waypoints`` (T, 2), ``p_brake`` (a probability) and the
    forecasts of the detected vehicles: ``forecast`` (N, K, T, 2) ego frame m, ``forecast_p`` (N, K)
    command probabilities and ``detections`` (N, 4) rows ``(score, x, y, yaw)``, score 0 for a row
    that holds no detection."""

    def __init__(self, cfg: LAVControllerConfig | None = None, dt: float = 0.1):
        cfg = cfg or LAVControllerConfig()
        self.cfg, self.dt = cfg, dt
        self.turn = PID(cfg.turn_kp, cfg.turn_ki, cfg.turn_kd, cfg.turn_n)
        self.speed = PID(cfg.speed_kp, cfg.speed_ki, cfg.speed_kd, cfg.speed_n)
        self.stopped_steps = 0
        self.force_steps = 0
        self.debug: dict[str, float | str] = {}

    def plan_collides(self, waypoints: np.ndarray, forecast: np.ndarray, forecast_p: np.ndarray, detections: np.ndarray) -> bool:
        """Whether a likely branch of a detected vehicle ahead comes within ``collide_m`` of the ego's
        plan at the same time step (LAV's ``plan_collide``)."""
        c = self.cfg
        for traj, probs, det in zip(forecast, forecast_p, detections):
            if det[0] <= 0 or traj[0, 0, 0] < -c.behind_m:
                continue
            likely = probs >= c.forecast_prob
            if likely.any() and np.linalg.norm(traj[likely] - waypoints[None], axis=-1).min() < c.collide_m:
                return True
        return False

    def step(self, out: Mapping[str, np.ndarray], speed: float, lidar_bev: np.ndarray | None = None) -> np.ndarray:
        c = self.cfg
        wp = np.asarray(out["waypoints"], dtype=np.float64)
        speed = float(speed)
        desired = float(np.linalg.norm(np.diff(wp, axis=0), axis=1).mean()) / c.waypoint_dt
        aim = wp[c.aim_index]
        steer = float(np.clip(self.turn.step(math.degrees(math.atan2(float(aim[1]), float(aim[0]))) / 90.0), -1.0, 1.0))
        brake = desired < c.brake_speed
        throttle = float(np.clip(self.speed.step(float(np.clip(desired - speed, 0.0, c.clip_delta))), 0.0, c.max_throttle))
        throttle = 0.0 if brake else throttle
        reason = "plan" if brake else "free"
        if float(out["p_brake"]) > c.brake_prob:
            throttle, brake, reason = 0.0, True, "brake_head"
        elif self.plan_collides(wp, np.asarray(out["forecast"]), np.asarray(out["forecast_p"]), np.asarray(out["detections"])):
            throttle, brake, reason = 0.0, True, "forecast"
        if speed > c.max_speed:
            throttle = 0.0
        self.stopped_steps = self.stopped_steps + 1 if speed < 0.1 else 0
        if self.stopped_steps * self.dt >= c.force_move_after_s:
            self.force_steps, self.stopped_steps = max(1, round(c.force_move_for_s / self.dt)), 0
        if self.force_steps > 0:
            self.force_steps -= 1
            throttle, brake, reason = max(c.force_move_throttle, throttle), False, "force_move"
        self.debug = {"desired_speed": desired, "reason": reason}
        return np.array([steer, throttle, float(brake)], dtype=np.float32)
