"""Simulator speed: ticks/s of the physics + criteria with long-suite traffic, policy frames/s with
every sensor rendered, a per-part breakdown, and highway-env's own ``intersection-v1`` (rendering
off) measured in the same run for reference. Prints one JSON line.

    python benchmarks/bench_sim.py [--ticks 3000] [--route 0]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import gymnasium
import numpy as np


def bench_highway_env(steps: int) -> dict:
    """highway-env ``intersection-v1``: random continuous actions, auto-reset, rendering off."""
    import highway_env  # noqa: F401  (registers the envs)

    env = gymnasium.make("intersection-v1", render_mode=None)
    env.reset(seed=0)
    env.action_space.seed(0)
    cfg = env.unwrapped.config
    ticks_per_step = cfg["simulation_frequency"] // cfg["policy_frequency"]
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    wall = time.perf_counter() - t0
    return {"env_steps_per_s": steps / wall, "ticks_per_s": steps * ticks_per_step / wall, "ticks_per_step": ticks_per_step}


def bench_town(ticks: int, route: int) -> dict:
    """The long suite's traffic in the evaluation town, ego driven by the expert, sensors off."""
    from robustdrive.sim.criteria import Criteria
    from robustdrive.sim.expert import Expert
    from robustdrive.sim.routes import load_suite
    from robustdrive.sim.town import make_town
    from robustdrive.sim.traffic import TrafficConfig
    from robustdrive.sim.world import World

    suite = load_suite("long")
    r = suite.route(route)
    world = World(make_town(r.town), r, TrafficConfig(**suite.traffic), seed=0)
    criteria, expert = Criteria(world), Expert(world)
    t_phys = t_crit = t_exp = 0.0
    control = np.zeros(3)
    for k in range(ticks):
        if k % 2 == 0:
            t = time.perf_counter()
            control = expert.control(expert.plan())
            t_exp += time.perf_counter() - t
        t = time.perf_counter()
        world.tick(control)
        t_phys += time.perf_counter() - t
        t = time.perf_counter()
        criteria.tick()
        t_crit += time.perf_counter() - t
        if criteria.terminated:
            break
    n = k + 1
    return {
        "ticks": n, "ticks_per_s": n / (t_phys + t_crit), "ticks_per_s_with_expert": n / (t_phys + t_crit + t_exp),
        "npc_vehicles": len(world.traffic.vehicles), "pedestrians": len(world.walkers.xy), "lanes": len(world.town.lanes),
        "ms_per_tick": {"physics": 1e3 * t_phys / n, "criteria": 1e3 * t_crit / n, "expert_per_frame": 2e3 * t_exp / n},
        "route_completion": criteria.route_completion_percent(),
    }


def bench_sensors(frames: int, route: int) -> dict:
    """Policy frames (10 Hz: two ticks + criteria + every sensor + privileged info) through the env."""
    from robustdrive.sim.env import TownEnv

    env = TownEnv(config={"suite": "long", "route": route})
    obs, info = env.reset(seed=0)
    t_cam = t_lidar = 0.0
    t0 = time.perf_counter()
    for _ in range(frames):
        obs, _, term, trunc, info = env.step(env.expert.control(env.expert_plan))
        if term or trunc:
            obs, info = env.reset(seed=1)
    wall = time.perf_counter() - t0
    w = env.world
    boxes = w.dynamic_render_boxes()
    for _ in range(50):
        t = time.perf_counter()
        env.sensors.render_camera(w.ego.position, w.ego.heading, boxes)
        t_cam += time.perf_counter() - t
        t = time.perf_counter()
        env.sensors.render_lidar(w.ego.position, w.ego.heading, boxes)
        t_lidar += time.perf_counter() - t
    return {"frames_per_s_with_sensors": frames / wall, "ms_per_frame": 1e3 * wall / frames, "camera_ms": t_cam / 50 * 1e3, "lidar_ms": t_lidar / 50 * 1e3}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--ticks", type=int, default=3000)
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--route", type=int, default=0)
    p.add_argument("--he-steps", type=int, default=150)
    a = p.parse_args()
    he = bench_highway_env(a.he_steps)
    town = bench_town(a.ticks, a.route)
    sensors = bench_sensors(a.frames, a.route)
    out = {
        "ticks_per_s": round(town["ticks_per_s"], 1),
        "ticks_per_s_with_expert": round(town["ticks_per_s_with_expert"], 1),
        "frames_per_s_with_sensors": round(sensors["frames_per_s_with_sensors"], 1),
        "highway_env_intersection_v1_ticks_per_s": round(he["ticks_per_s"], 1),
        "speedup_vs_highway_env": round(town["ticks_per_s"] / he["ticks_per_s"], 2),
        "breakdown_ms": {**{k: round(v, 3) for k, v in town["ms_per_tick"].items()},
                         "camera_per_frame": round(sensors["camera_ms"], 3), "lidar_per_frame": round(sensors["lidar_ms"], 3),
                         "env_frame_total": round(sensors["ms_per_frame"], 3)},
        "scene": {"npc_vehicles": town["npc_vehicles"], "pedestrians": town["pedestrians"], "lanes": town["lanes"], "ticks": town["ticks"]},
        "highway_env": {k: round(v, 1) for k, v in he.items()},
        "python": platform.python_version(), "machine": platform.machine(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
