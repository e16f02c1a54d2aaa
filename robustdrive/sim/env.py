"""The gymnasium environment ``robustdrive/Town-v0``.

Configured like highway-env, with a config dict (:meth:`TownEnv.default_config`) or the same keys
as keyword arguments: ``gymnasium.make("robustdrive/Town-v0", suite="long", route=3)`` once
``robustdrive`` is imported, or ``gymnasium.make("robustdrive:robustdrive/Town-v0", ...)`` from a
script that has not imported it (gymnasium 1.x imports the module named before the colon; it has no
plugin entry points any more). One ``step`` is one policy frame: the action ``[steer, throttle,
brake]`` is held for ``physics_hz / policy_hz`` physics ticks, every criterion runs on every tick,
and the observation follows DESIGN §3. ``info["privileged"]`` carries the ground truth for labels,
attacks and reports; ``info["events"]`` the leaderboard events of the frame.

Reward: the route completion gained this step, in percentage points of the route (the leaderboard's
RC; an episode that completes its route sums to 100). Infractions do not enter the reward; they are
in ``info["events"]`` and in :meth:`TownEnv.route_record`, which scores DS/RC/IS.

Episode end, as the leaderboard ends a route: ``terminated`` when the route is completed, the ego
deviates from it (30 m) or is blocked (180 s below 0.1 m/s); ``truncated`` at the route timeout,
``int(0.8 s/m * route length + 5 s)`` of simulated time. The env truncates itself, so the
registered spec has no ``max_episode_steps`` (gymnasium adds no TimeLimit); the step at which the
timeout falls is :attr:`TownEnv.max_episode_steps` after ``reset``.
"""

from __future__ import annotations

import functools
import json
import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from robustdrive.config import from_dict
from robustdrive.scoring import RouteRecord
from robustdrive.sim.actors import LightState
from robustdrive.sim.criteria import Criteria, CriteriaConfig
from robustdrive.sim.expert import Expert, ExpertConfig
from robustdrive.sim.geometry import world_to_ego, yaw_world_to_ego
from robustdrive.sim.routes import load_suite
from robustdrive.sim.sensors import SensorConfig, SensorSuite
from robustdrive.sim.town import make_town
from robustdrive.sim.traffic import TrafficConfig
from robustdrive.sim.world import World, static_render_boxes

COMMANDS = {"follow": 0, "left": 1, "right": 2, "straight": 3}
BOX_CLASSES = {"vehicle": 0, "pedestrian": 1, "obstacle": 2}


@functools.lru_cache(maxsize=4)
def _sensor_suite(town_name: str, sensors_json: str) -> SensorSuite:
    """One renderer per (town, sensor config): the static geometry is gridded once per process."""
    town = make_town(town_name)
    return SensorSuite(SensorConfig.from_dict(json.loads(sensors_json)), town.ground, static_render_boxes(town))


class TownEnv(gym.Env):
    """Closed-loop driving on one route of a suite."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: dict | None = None, render_mode: str | None = None, **keys):
        """``config`` and ``keys`` are env config keys (:meth:`default_config`), ``keys`` winning,
        so ``gymnasium.make(ID, suite="long", route=3)`` works as ``config={...}`` does."""
        self.config = self.default_config()
        self.configure({**(config or {}), **keys})
        self.render_mode = render_mode
        self.world: World | None = None
        self.define_spaces()

    @classmethod
    def default_config(cls) -> dict:
        return {
            "suite": "smoke",  # suite name (robustdrive suites)
            "route": 0,  # route id or index within the suite
            "seed": 0,  # traffic seed (used when reset() gets none)
            "physics_hz": 20,  # physics and criteria rate [Hz]
            "policy_hz": 10,  # policy rate [Hz]; the control is held in between
            "sensors": SensorConfig().to_dict(),  # SensorConfig fields
            "render_sensors": True,  # False: rgb/lidar are zeros (fast expert runs)
            "traffic": None,  # TrafficConfig overrides, e.g. {"n_vehicles": 0}; None = the suite's
            "scoring": "lb1",  # leaderboard version of the criteria thresholds
            "expert": {},  # ExpertConfig overrides (for the privileged expert_waypoints)
            "expert_labels": True,  # False: the expert does not plan each frame and expert_waypoints/headings are None
            "labels": True,  # False: seg_front, seg_bev, depth_front and boxes are None (a driving run reads none of them)
        }

    def configure(self, config: dict) -> None:
        """Merge a (partial) config. Everything is validated first, with errors that list the valid
        choices; a rejected config leaves the env as it was."""
        unknown = set(config) - set(self.config)
        if unknown:
            raise ValueError(f"unknown env config keys {sorted(unknown)}; valid keys: {', '.join(self.config)}")
        c = {**self.config, **config}
        suite = load_suite(c["suite"])
        suite.route(c["route"])
        if not (isinstance(c["physics_hz"], int) and isinstance(c["policy_hz"], int)
                and c["physics_hz"] > 0 and c["policy_hz"] > 0 and c["physics_hz"] % c["policy_hz"] == 0):
            raise ValueError(f"physics_hz ({c['physics_hz']}) must be a positive multiple of policy_hz ({c['policy_hz']})")
        sensor_cfg = SensorConfig.from_dict(c["sensors"]) if isinstance(c["sensors"], dict) else c["sensors"]
        criteria_cfg = CriteriaConfig.for_mode(c["scoring"])
        traffic = {**suite.traffic, **(c["traffic"] or {})}
        traffic_cfg = from_dict(TrafficConfig, traffic, "traffic config")
        expert_cfg = from_dict(ExpertConfig, c["expert"], "expert config")
        self.config = c
        self.sensor_cfg, self.criteria_cfg, self.traffic_cfg, self.expert_cfg = sensor_cfg, criteria_cfg, traffic_cfg, expert_cfg

    def define_spaces(self) -> None:
        s = self.sensor_cfg
        self.observation_space = spaces.Dict({
            "rgb": spaces.Box(0, 255, (s.camera_height_px, s.camera_width_px, 3), np.uint8),
            "lidar_bev": spaces.Box(0.0, 1.0, (2, s.bev_height_px, s.bev_width_px), np.float32),
            "speed": spaces.Box(0.0, 100.0, (), np.float32),
            "target_point": spaces.Box(-1e4, 1e4, (2,), np.float32),
            "command": spaces.Box(0, 3, (), np.int8),
            "prev_control": spaces.Box(np.array([-1, 0, 0], np.float32), np.array([1, 1, 1], np.float32), (3,), np.float32),
        })
        self.action_space = spaces.Box(np.array([-1, 0, 0], np.float32), np.array([1, 1, 1], np.float32), (3,), np.float32)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options and "config" in options:
            self.configure(options["config"])
            self.define_spaces()
        c = self.config
        suite = load_suite(c["suite"])
        self.route = suite.route(c["route"])
        town = make_town(self.route.town)
        episode_seed = int(seed if seed is not None else c["seed"])
        self.world = World(town, self.route, self.traffic_cfg, episode_seed, dt=1.0 / c["physics_hz"])
        self.criteria = Criteria(self.world, self.criteria_cfg)
        self.expert = Expert(self.world, self.expert_cfg, np.random.default_rng(episode_seed))
        self.sensors = _sensor_suite(town.name, json.dumps(self.sensor_cfg.to_dict(), sort_keys=True)) if c["render_sensors"] else None
        self.prev_control = np.zeros(3, np.float32)
        self.events: list = []
        self._key_s = self._key_points()
        obs, info = self._observe([])
        return obs, info

    def step(self, action):
        action = np.asarray(action, dtype=np.float32).reshape(3)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite [steer, throttle, brake], got {action}")
        action = np.clip(action, self.action_space.low, self.action_space.high)
        w = self.world
        rc_before = self.criteria.route_completion_percent()
        new = []
        for _ in range(self.config["physics_hz"] // self.config["policy_hz"]):
            w.tick(action)
            new += self.criteria.tick()
            if self.criteria.terminated:
                break
        self.prev_control = action
        self.events += new
        reward = float(self.criteria.route_completion_percent() - rc_before)
        terminated = self.criteria.terminated and not self.criteria.timed_out
        truncated = self.criteria.timed_out
        obs, info = self._observe(new)
        return obs, reward, terminated, truncated, info

    @property
    def max_episode_steps(self) -> int | None:
        """The step at which this episode's route timeout truncates it (None before ``reset``):
        physics ticks advance ``world.time`` by ``world.dt`` until it reaches the criteria's
        ``timeout_s``, ``physics_hz / policy_hz`` ticks a step."""
        if self.world is None:
            return None
        t, ticks, dt = 0.0, 0, self.world.dt
        while t < self.criteria.timeout_s:  # the world's own float accumulation, tick by tick
            t += dt
            ticks += 1
        return math.ceil(ticks / (self.config["physics_hz"] // self.config["policy_hz"]))

    def route_record(self, index: int = 0, duration_system_s: float = 0.0, route_id: str | None = None) -> RouteRecord:
        """The leaderboard record of the episode so far (call after termination)."""
        events = self.criteria.finalize()
        return RouteRecord(route_id or self.route.id, index, self.world.path.length, events, timed_out=self.criteria.timed_out,
                           duration_game_s=self.world.time, duration_system_s=duration_system_s)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from robustdrive.sim.video import compose_frame

        return compose_frame(self)

    # ------------------------------------------------------------------ observation
    def _key_points(self) -> np.ndarray:
        """Route arc positions of the sparse key points the target point walks along: every 25 m,
        plus the start and end of each junction."""
        path = self.world.path
        pts = set(np.arange(0.0, path.length, 25.0).round(1))
        changes = np.where(np.diff(path.is_junction.astype(int)) != 0)[0]
        pts.update(path.accum[changes].round(1))
        pts.add(round(path.length, 1))
        return np.array(sorted(pts))

    def _command(self) -> int:
        w = self.world
        path = w.path
        for road, _control, connector in path.junction_passages():
            d = path.accum[path.index_of_lane_end(road)] - w.progress_m
            if 0 <= d < 30.0:
                return COMMANDS[w.town.lanes[connector].maneuver]
            if d >= 30.0:
                break
        return COMMANDS["follow"]

    def _observe(self, new_events):
        w = self.world
        ego = w.ego
        path = w.path
        k = int(np.searchsorted(self._key_s, w.progress_m + 4.0))
        target_s = self._key_s[min(k, len(self._key_s) - 1)]
        target_world = path.pose_at(target_s)[0]
        labels = self.config["labels"]
        sensors = self.sensors.render(ego.position, ego.heading, w.dynamic_render_boxes(), labels) if self.sensors else {}
        s = self.sensor_cfg
        obs = {
            "rgb": sensors.get("rgb", np.zeros((s.camera_height_px, s.camera_width_px, 3), np.uint8)),
            "lidar_bev": sensors.get("lidar_bev", np.zeros((2, s.bev_height_px, s.bev_width_px), np.float32)),
            "speed": np.array(ego.speed, np.float32),
            "target_point": world_to_ego(target_world, ego.position, ego.heading).astype(np.float32),
            "command": np.array(self._command(), np.int8),
            "prev_control": self.prev_control.astype(np.float32),
        }
        # nothing in the expert's plan or the labels feeds back into the world, so skipping them (a
        # clean run of a learned model reads neither) changes no trajectory
        plan = self.expert_plan = self.expert.plan() if self.config["expert_labels"] else None
        state, stop_dist, _ = w.light_for_ego()
        stop_line_x = stop_dist + 0.0 if state != LightState.NONE else float("inf")
        privileged = {
            "seg_front": sensors.get("seg_front"),
            "seg_bev": sensors.get("seg_bev"),
            "depth_front": sensors.get("depth_front"),
            "light_state": int(state),
            "stop_line_x": float(stop_line_x),
            "stop_sign": bool(self.criteria.stop_sign_pending()),
            "expert_waypoints": plan.waypoints if plan is not None else None,
            "expert_headings": plan.headings if plan is not None else None,
            "boxes": self._boxes() if labels else None,
            "route_progress": float(w.progress_m),
            "route_completion": float(self.criteria.route_completion_percent()),
            "ego_pose": (float(ego.position[0]), float(ego.position[1]), float(ego.heading)),
        }
        info = {"privileged": privileged, "events": [e.to_dict() for e in new_events], "time": float(w.time), "frame": int(w.frame)}
        return obs, info

    def _boxes(self, radius_m: float = 40.0) -> np.ndarray:
        """Nearby actors in the ego frame: rows of (class, x, y, yaw, length, width, speed)."""
        w = self.world
        ego = w.ego
        veh, walk = w.traffic.vehicles, w.walkers
        rows = []
        groups = [("vehicle", veh.xy, veh.heading, veh.length, veh.width, veh.v),
                  ("pedestrian", walk.xy, walk.heading, np.full(len(walk.xy), walk.LENGTH), np.full(len(walk.xy), walk.WIDTH),
                   np.where(walk.moving, walk.speed, 0.0))]
        props = w.scripted_props
        if props:
            groups.append(("obstacle", np.array([p.xy for p in props]), np.array([p.yaw for p in props]),
                           np.array([p.length for p in props]), np.array([p.width for p in props]), np.zeros(len(props))))
        for name, xy, yaw, length, width, speed in groups:
            if not len(xy):
                continue
            near = np.hypot(*(xy - ego.position).T) < radius_m
            local = world_to_ego(xy[near], ego.position, ego.heading)
            for j, p in zip(np.where(near)[0], local):
                rows.append((BOX_CLASSES[name], p[0], p[1], yaw_world_to_ego(yaw[j], ego.heading), length[j], width[j], speed[j]))
        return np.array(rows, np.float32).reshape(-1, 7)
