"""A fingerprint of the simulator's output: SHA-256 over 1500 expert-driven frames of long_00,
long_05, dense_00 and dense_03 (every observation, the privileged labels, the events and the route
records), with the process time per frame. An optimisation that claims to change no double must
leave the hash unchanged. Prints one JSON line.

    python benchmarks/sim_hash.py
"""

from __future__ import annotations

import hashlib
import json
import time

import numpy as np

from robustdrive.models import load_model
from robustdrive.sim.env import TownEnv

EPISODES = (("long", "long_00", 400), ("long", "long_05", 400), ("dense", 0, 400), ("dense", 3, 300))


def main() -> None:
    h, cpu, frames = hashlib.sha256(), 0.0, 0
    for suite, route, n in EPISODES:
        env = TownEnv(config={"suite": suite, "route": route})
        env.reset(seed=1)
        controller = load_model("expert").start(env)
        t = time.process_time()
        for _ in range(n):
            obs, _, terminated, truncated, info = env.step(controller.step({}, 0.0))
            for key in ("rgb", "lidar_bev", "speed", "target_point", "command"):
                h.update(np.ascontiguousarray(obs[key]).tobytes())
            p = info["privileged"]
            for key in ("seg_front", "seg_bev", "depth_front", "expert_waypoints", "boxes"):
                h.update(np.ascontiguousarray(p[key]).tobytes())
            h.update(repr((p["light_state"], p["stop_line_x"], p["stop_sign"], p["route_progress"], info["events"])).encode())
            frames += 1
            if terminated or truncated:
                break
        cpu += time.process_time() - t
        h.update(repr(env.route_record().to_dict()).encode())
    print(json.dumps({"sha256": h.hexdigest(), "frames": frames, "cpu_ms_per_frame": round(1000 * cpu / frames, 3)}))


if __name__ == "__main__":
    main()
