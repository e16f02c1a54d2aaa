"""A video of one episode (``robustdrive render``): the model drives a route through the rollout
(the one frame pipeline, at batch width 1), and each policy frame is composed from the camera as
the policy saw it (attacked or not), the BEV, the map and the predicted and expert waypoints."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class EpisodeVideo:
    """The frames of one driven episode, and what happened in it."""

    frames: list[np.ndarray]  # RGB uint8 video frames, one per policy step
    fps: int  # the policy rate, Hz
    driven_s: float  # simulated time driven, s
    events: int  # infraction events
    error: str | None  # the traceback when the episode crashed (the frames up to it are kept)


def render_episode(policy: Any, suite: str, route_id: str, *, attack: Any = None, seed: int = 0,
                   max_seconds: float | None = None, label: str = "") -> EpisodeVideo:
    """Drive ``policy`` on route ``route_id`` of ``suite`` (``attack`` on its camera, the episode and
    the attack seeded with ``seed``) until the route ends or ``max_seconds`` of driving, composing
    a video frame per policy step titled ``label``."""
    from robustdrive.bench.rollout import Rollout
    from robustdrive.sim.env import TownEnv
    from robustdrive.sim.video import compose_frame

    rollout = Rollout(policy, 1, attack)
    env = TownEnv(config={"suite": suite, "route": route_id, **rollout.env_config(), "render_sensors": True, "expert_labels": True,
                          "labels": True})
    slot = rollout.start(0, env, seed=seed, attack_seed=seed)
    fps = int(env.config["policy_hz"])
    max_frames = int(max_seconds * fps) if max_seconds else None
    frames: list[np.ndarray] = []
    while rollout.live and not (max_frames and len(frames) >= max_frames):
        obs, p = slot.obs, slot.info["privileged"]
        plan = rollout.step()
        rgb = obs["rgb"] if attack is None else (plan.seen_rgb[0].permute(1, 2, 0).clamp(0, 1).cpu().numpy() * 255).round().astype("uint8")
        predicted = plan.out["waypoints"][0].cpu().numpy() if "waypoints" in plan.out else None
        frames.append(compose_frame(env, rgb, obs["lidar_bev"], p["seg_bev"], p["expert_waypoints"], title=label, predicted=predicted))
    return EpisodeVideo(frames, fps, float(env.world.time), len(env.events), slot.error)
