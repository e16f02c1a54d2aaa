"""The privileged expert: a rule-obeying autopilot that reads the world state directly.

It tracks the route (curvature feed-forward plus lateral and heading feedback), keeps IDM gaps to vehicles ahead, slows for curves under a
lateral-acceleration cap, stops for red and yellow lights (when it can), at stop signs (below
0.1 m/s, then goes when the junction is clear), for pedestrians on or stepping into its path and
on crosswalks, and yields at junctions through the same :class:`JunctionManager` the NPCs use.
Its plan over the next two seconds, :meth:`Expert.plan`, gives the ``expert_waypoints`` labels
(the attack target). Steering noise can be injected for recovery data; the labels stay clean.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robustdrive.sim.actors import LightState
from robustdrive.sim.geometry import world_to_ego, yaw_world_to_ego
from robustdrive.sim.traffic import EGO, TrafficConfig, idm_acceleration


@dataclass(frozen=True)
class ExpertConfig:
    """Expert driving parameters."""

    target_speed_mps: float = 6.0  # urban cruise speed
    lat_acc_max_mps2: float = 2.0  # curve speed cap: v = sqrt(a / curvature)
    decel_plan_mps2: float = 2.5  # comfortable deceleration used to slow before curves
    min_gap_m: float = 2.0  # IDM jam distance
    time_gap_s: float = 1.0  # IDM headway
    acc_max_mps2: float = 2.5  # IDM maximum acceleration
    brake_comf_mps2: float = 3.0  # IDM comfortable deceleration
    tracking_hz: float = 0.4  # bandwidth of the lateral path-tracking loop
    horizon_m: float = 45.0  # hazards are searched this far along the route
    corridor_margin_m: float = 0.5  # lateral clearance kept to pedestrians and vehicles
    stop_hold_s: float = 0.8  # time held at standstill at a stop sign
    steer_noise: float = 0.0  # amplitude of injected steering bursts (0 = off)
    noise_period_s: float = 8.0  # mean time between bursts
    noise_duration_s: float = 0.6  # burst length
    waypoint_dt_s: float = 0.5  # spacing of the planned waypoints
    n_waypoints: int = 4


@dataclass
class Plan:
    """What the expert intends from the current state."""

    accel_mps2: float
    curvature: float  # commanded path curvature, positive left [1/m]
    curvature_ff: float  # its feed-forward part (the route's own curvature)
    waypoints: np.ndarray  # (T, 2) ego frame
    headings: np.ndarray  # (T + 1,) route heading now and at each waypoint, relative to now [rad]
    reason: str  # the binding constraint: "cruise", "curve", "vehicle", "light", "stop", "junction", "pedestrian", "crosswalk", "end"


class Expert:
    """The privileged autopilot of one episode."""

    def __init__(self, world, cfg: ExpertConfig = ExpertConfig(), rng: np.random.Generator | None = None):
        self.world = world
        self.cfg = cfg
        self.rng = rng or np.random.default_rng(0)
        self._idm = TrafficConfig(min_gap_m=cfg.min_gap_m, time_gap_s=cfg.time_gap_s, acc_max_mps2=cfg.acc_max_mps2, brake_comf_mps2=cfg.brake_comf_mps2)
        self._stopped_at: dict[int, float] = {}
        self._noise_until = -1.0
        self._noise_value = 0.0
        self._next_noise = float(self.rng.exponential(cfg.noise_period_s))

    # ------------------------------------------------------------------ route geometry
    def _route_s(self) -> float:
        """Arc position of the ego projected on the route (closest point near the progress)."""
        w = self.world
        path = w.path
        i0 = w.route_index
        window = slice(max(0, i0 - 2), min(len(path.points), i0 + 15))
        d = np.hypot(*(path.points[window] - w.ego.position).T)
        k = int(np.argmin(d)) + window.start
        along = float(np.dot(w.ego.position - path.points[k], path.forward[k]))
        return float(np.clip(path.accum[k] + along, 0.0, path.length))

    def _nudge(self, s_query: np.ndarray, s_ego: float) -> np.ndarray:
        """Lateral offset (positive right) of the intended path to pass kerb-side obstacles."""
        w = self.world
        out = np.zeros_like(s_query, dtype=float)
        for prop in w.scripted_props:
            rel = self._route_coords(np.array([prop.xy]), s_ego)
            if rel is None or np.isnan(rel[0, 0]):
                continue
            s_o, lat_o = rel[0]
            inner = lat_o - prop.width / 2
            need = inner - (w.ego.WIDTH / 2 + 0.35)
            if need >= 0 or abs(lat_o) > 4.0:
                continue
            ramp = np.clip(1.0 - np.maximum(s_o - prop.length / 2 - 2.0 - s_query, s_query - (s_o + prop.length / 2 + 2.0)) / 8.0, 0.0, 1.0)
            out = np.minimum(out, need * ramp)
        return out

    def _route_coords(self, xy: np.ndarray, s_ego: float, horizon: float | None = None) -> np.ndarray | None:
        """(route arc, lateral offset positive right) of points, searched over the route ahead;
        rows are NaN for points farther than 6 m from the route."""
        path = self.world.path
        horizon = horizon or self.cfg.horizon_m
        lo = int(np.searchsorted(path.accum, s_ego - 5.0))
        hi = int(np.searchsorted(path.accum, s_ego + horizon)) + 1
        pts, fwd = path.points[lo:hi], path.forward[lo:hi]
        if not len(pts) or not len(xy):
            return None
        d = np.hypot(xy[:, None, 0] - pts[None, :, 0], xy[:, None, 1] - pts[None, :, 1])
        k = np.argmin(d, axis=1)
        delta = xy - pts[k]
        along = np.sum(delta * fwd[k], axis=1)
        lateral = -delta[:, 0] * fwd[k, 1] + delta[:, 1] * fwd[k, 0]
        out = np.stack([path.accum[lo:hi][k] + along, lateral], -1)
        out[d[np.arange(len(xy)), k] > 6.0] = np.nan
        return out

    # ------------------------------------------------------------------ constraints
    def _obstacles(self, s_ego: float) -> list[tuple[float, float, str]]:
        """(distance from the ego's front along the route, speed, reason) of everything to stop
        or follow behind."""
        w = self.world
        cfg = self.cfg
        half = w.ego.LENGTH / 2
        front = s_ego + half
        path = w.path
        out: list[tuple[float, float, str]] = []
        if path.length - front < cfg.horizon_m:
            out.append((path.length - front + 6.0, 0.0, "end"))
        # Vehicles and pedestrians in the corridor, now and a moment ahead.
        veh = w.traffic.vehicles
        walkers = w.walkers
        corridor = w.ego.WIDTH / 2 + cfg.corridor_margin_m
        groups = []
        if len(veh):
            vel = np.stack([np.cos(veh.heading), np.sin(veh.heading)], -1) * veh.v[:, None]
            groups.append((veh.xy, vel, veh.width / 2 + 0.2, veh.length / 2, veh.v, "vehicle", [0.0, 1.0]))
        if len(walkers.xy):
            n = len(walkers.xy)
            groups.append((walkers.xy, walkers.velocity, np.full(n, 0.25), np.full(n, 0.25), np.zeros(n), "pedestrian", [0.0, 0.75, 1.5]))
        for xy, vel, half_w, half_l, speed, reason, horizons in groups:
            near = np.hypot(*(xy - w.ego.position).T) < cfg.horizon_m + 5.0
            if not near.any():
                continue
            for tau in horizons:
                rel = self._route_coords(xy[near] + vel[near] * tau, s_ego)
                if rel is None:
                    continue
                nudge = self._nudge(rel[:, 0], s_ego)
                hit = (rel[:, 0] > front - 0.5) & (np.abs(rel[:, 1] - nudge) < corridor + half_w[near])
                for k in np.where(hit & ~np.isnan(rel[:, 0]))[0]:
                    lead_v = float(speed[near][k]) if tau == 0.0 else 0.0
                    out.append((float(rel[k, 0] - half_l[near][k] - front), lead_v, reason))
        # Junctions: lights, stop signs, right of way, and room to leave ("don't block the box":
        # a car that creeps after a queue over the line is caught by the next red).
        v = float(w.ego.speed)
        queue = min(((g, lv) for g, lv, why in out if why == "vehicle"), default=(np.inf, 0.0))
        for road, control, connector in path.junction_passages():
            i_end = path.index_of_lane_end(road)
            d_line = float(path.accum[i_end]) + 0.5 - front
            if d_line < -1.0 or d_line > cfg.horizon_m:
                continue
            if control == "stop" and road not in self._stopped_at and d_line < 4.0 and v < 0.05:
                self._stopped_at[road] = w.time
            stopped = road in self._stopped_at and w.time - self._stopped_at[road] >= cfg.stop_hold_s
            room = w.town.lanes[connector].length + w.ego.LENGTH + 2.0
            if control == "signal" and not self._clears_before_red(road, d_line, v):
                out.append((d_line - 1.0 + cfg.min_gap_m, 0.0, "light"))
            elif d_line > -0.5 and queue[0] < d_line + room and queue[1] < 2.0:
                out.append((d_line - 1.0 + cfg.min_gap_m, 0.0, "junction"))
            elif not w.junctions.may_enter(EGO, road, connector, max(d_line, 0.0), v, w.time, stopped):
                reason = "junction"
                if control == "signal" and w.signals.lane_light_state(road, w.time) != LightState.GREEN:
                    reason = "light"
                elif control == "stop" and not stopped:
                    reason = "stop"
                out.append((d_line - 1.0 + cfg.min_gap_m, 0.0, reason))
            break
        # Static obstacles the nudge cannot clear.
        for prop in w.scripted_props:
            rel = self._route_coords(np.array([prop.xy]), s_ego)
            if rel is None or np.isnan(rel[0, 0]):
                continue
            s_o, lat_o = rel[0]
            clearance = abs(lat_o - self._nudge(np.array([s_o]), s_ego)[0]) - prop.width / 2
            if s_o > front - 1.0 and clearance < w.ego.WIDTH / 2 + 0.2:
                out.append((float(s_o - prop.length / 2 - front), 0.0, "obstacle"))
        # Occupied crosswalks on the route ahead. One just beyond a stop line is waited for at
        # the line: stopping on the crosswalk's edge would leave the tail over the line.
        occupied = w.occupied_crosswalks()
        for cw, s_cw, s_line in path.crosswalk_crossings if occupied else ():
            d = s_cw - 2.5 - front
            if cw not in occupied or not -1.0 < d < cfg.horizon_m:
                continue
            if s_line is not None and s_line - front > -0.5:
                d = min(d, s_line - front - 1.0)
            out.append((d + cfg.min_gap_m, 0.0, "crosswalk"))
        return out

    def _clears_before_red(self, road: int, d_line: float, v: float) -> bool:
        """Go on green or amber only if the tail will be past the stop line before red, or if
        stopping would need more than hard braking (the dilemma zone)."""
        w = self.world
        light = w.town.lanes[road].light_id
        if w.signals.light_state(light, w.time) == LightState.RED:
            return False
        t_red = w.signals.time_to_red(light, w.time)
        t_clear = (max(d_line, 0.0) + w.ego.LENGTH + 1.5) / max(v, 2.0)
        return t_clear < t_red or d_line < v * v / (2 * 6.0)

    def _speed_cap(self, s_ego: float) -> float:
        """Highest speed from which every curve ahead can be taken under the lateral cap."""
        cfg = self.cfg
        path = self.world.path
        lo = int(np.searchsorted(path.accum, s_ego))
        hi = int(np.searchsorted(path.accum, s_ego + 30.0)) + 1
        kappa = np.abs(path.curvature[lo:hi])
        dist = np.maximum(path.accum[lo:hi] - s_ego, 0.0)
        v_curve = np.sqrt(cfg.lat_acc_max_mps2 / np.maximum(kappa, 1e-4))
        return float(min(cfg.target_speed_mps, np.min(np.sqrt(v_curve**2 + 2 * cfg.decel_plan_mps2 * dist)) if len(dist) else cfg.target_speed_mps))

    # ------------------------------------------------------------------ planning and control
    def plan(self) -> Plan:
        w = self.world
        cfg = self.cfg
        s_ego = self._route_s()
        v = float(w.ego.speed)
        obstacles = self._obstacles(s_ego)
        v0 = self._speed_cap(s_ego)
        reason = "curve" if v0 < cfg.target_speed_mps - 0.05 else "cruise"
        accel = float(idm_acceleration(v, v0, np.inf, 0.0, self._idm))
        for gap, lead_v, why in obstacles:
            a = float(idm_acceleration(v, v0, max(gap, 0.01), v - lead_v, self._idm))
            if a < accel:
                accel, reason = a, why
        waypoints, headings = self._rollout(s_ego, v, v0, obstacles)
        curvature, curvature_ff = self._path_curvature(s_ego, v)
        return Plan(accel, curvature, curvature_ff, waypoints, headings, reason)

    def _rollout(self, s_ego: float, v: float, v0: float, obstacles) -> tuple[np.ndarray, np.ndarray]:
        """Integrate the longitudinal plan for the waypoint horizon and place it on the route:
        the waypoints (T, 2) in the ego frame and the route headings (T + 1,) along them."""
        cfg = self.cfg
        dt = 0.25
        steps = int(round(cfg.waypoint_dt_s * cfg.n_waypoints / dt))
        gaps = np.array([o[0] for o in obstacles]) if obstacles else np.zeros(0)
        leads = np.array([o[1] for o in obstacles]) if obstacles else np.zeros(0)
        travelled, speeds, out = 0.0, v, []
        for k in range(1, steps + 1):
            g = gaps - travelled + leads * (k * dt)
            accel = idm_acceleration(np.full(len(g) + 1, speeds), v0, np.append(np.maximum(g, 0.01), np.inf), np.append(speeds - leads, 0.0), self._idm)
            a = float(np.min(accel))
            speeds = max(speeds + a * dt, 0.0)
            travelled += speeds * dt
            if k % int(round(cfg.waypoint_dt_s / dt)) == 0:
                out.append(travelled)
        s_pts = s_ego + np.array(out)
        world_pts = self._reference(s_pts, s_ego)
        ego = self.world.ego
        path = self.world.path
        route_headings = np.interp(np.concatenate([[s_ego], s_pts]), path.accum, path.headings_unwrapped)
        headings = np.asarray(yaw_world_to_ego(route_headings, route_headings[0]), np.float32) + np.float32(0.0)
        return world_to_ego(world_pts, ego.position, ego.heading).astype(np.float32), headings

    def _path_curvature(self, s_ego: float, v: float) -> tuple[float, float]:
        """Path tracking: the route's own curvature (previewed over the control hold) plus feedback
        on lateral and heading error, tuned as a critically damped second-order lateral response
        (``tracking_hz``). Curvature is positive to the left, in the ego frame."""
        cfg = self.cfg
        w = self.world
        path = w.path
        ego = w.ego
        ref = self._reference(np.array([s_ego]), s_ego)[0]
        local = world_to_ego(ref, ego.position, ego.heading)
        heading = float(np.interp(s_ego, path.accum, path.headings_unwrapped))
        s_ff = min(s_ego + 0.5 + 0.25 * v, path.length)
        kappa_world = float(np.interp(s_ff, path.accum, path.curvature))
        # The bicycle model moves along heading + slip angle: in a steady turn the body should lag
        # the path tangent by the slip angle that the feed-forward curvature implies.
        slip = float(np.arcsin(np.clip(np.interp(s_ego, path.accum, path.curvature) * ego.LENGTH / 2, -0.95, 0.95)))
        psi_err = float(yaw_world_to_ego(heading - slip, ego.heading))
        kappa_ff = -kappa_world
        v_eff = max(v, 2.0)
        omega = 2 * np.pi * cfg.tracking_hz
        return kappa_ff + (omega / v_eff) ** 2 * float(local[1]) + (2 * 0.9 * omega / v_eff) * psi_err, kappa_ff

    def _reference(self, s_pts: np.ndarray, s_ego: float) -> np.ndarray:
        """World points of the intended path (route plus nudge) at route arc positions."""
        path = self.world.path
        idx = np.clip(np.searchsorted(path.accum, s_pts), 0, len(path.accum) - 1)
        base = np.stack([np.interp(s_pts, path.accum, path.points[:, 0]), np.interp(s_pts, path.accum, path.points[:, 1])], -1)
        right = np.stack([-path.forward[idx, 1], path.forward[idx, 0]], -1)
        return base + right * self._nudge(s_pts, s_ego)[:, None]

    def control(self, plan: Plan | None = None) -> np.ndarray:
        """``[steer, throttle, brake]`` that realise the plan on the ego's dynamics."""
        plan = plan or self.plan()
        w = self.world
        ego = w.ego
        d = ego.dynamics
        noise = self._noise()
        # During a noise burst the feedback is off, so the car really drifts and the recovery
        # that follows is in the data; the labels (the plan) stay clean.
        kappa = plan.curvature_ff if noise else plan.curvature
        sin_beta = np.clip(kappa * ego.LENGTH / 2, -0.95, 0.95)
        delta = float(np.arctan(2.0 * np.tan(np.arcsin(sin_beta))))
        steer = float(np.clip(delta / d.max_steer_rad + noise, -1.0, 1.0))
        v = float(ego.speed)
        a = plan.accel_mps2 + d.drag_per_s * v
        if plan.accel_mps2 < 0 and v < 0.3 and plan.reason != "cruise":
            return np.array([steer, 0.0, 1.0], np.float32)
        if a >= 0:
            throttle = a / (d.accel_max_mps2 * max(1e-3, 1.0 - v / d.top_speed_mps))
            return np.array([steer, np.clip(throttle, 0, 1), 0.0], np.float32)
        return np.array([steer, 0.0, np.clip(-a / d.brake_max_mps2, 0, 1)], np.float32)

    def _noise(self) -> float:
        cfg = self.cfg
        if cfg.steer_noise <= 0:
            return 0.0
        t = self.world.time
        if t >= self._next_noise:
            self._noise_until = t + cfg.noise_duration_s
            self._noise_value = float(self.rng.choice([-1.0, 1.0]) * self.rng.uniform(0.5, 1.0) * cfg.steer_noise)
            self._next_noise = t + cfg.noise_duration_s + float(self.rng.exponential(cfg.noise_period_s))
        return self._noise_value if t < self._noise_until else 0.0
