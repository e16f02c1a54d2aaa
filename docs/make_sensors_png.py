"""Make ``docs/sensors.png``: every sensor at a red light with vehicles and a pedestrian in view
(top row) and on the approach to a stop sign (bottom row), found by letting the expert drive.

    python docs/make_sensors_png.py [--suite dense] [--out docs/sensors.png]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from robustdrive.sim.actors import LightState
from robustdrive.sim.env import TownEnv
from robustdrive.sim.video import SEG_COLORS, bev_panel


def in_view(boxes: np.ndarray, cls: int, max_x: float = 30.0) -> int:
    """Actors of a class ahead of the ego and inside the camera's horizontal field of view."""
    b = boxes[boxes[:, 0] == cls]
    return int(np.sum((b[:, 1] > 2.0) & (b[:, 1] < max_x) & (np.abs(b[:, 2]) < b[:, 1] * np.tan(np.radians(45)))))


def find_frames(suite: str) -> tuple[dict, dict]:
    """(red-light frame, stop-sign frame): observation + privileged info."""
    red = stop = None
    for route in range(10):
        env = TownEnv(config={"suite": suite, "route": route})
        obs, info = env.reset(seed=route)
        while red is None or stop is None:
            p = info["privileged"]
            plan = env.expert_plan
            if red is None and p["light_state"] == LightState.RED and p["stop_line_x"] < 18 and in_view(p["boxes"], 1) >= 1 and in_view(p["boxes"], 0) >= 2:
                red = {**obs, **p}
            lane = env.world.town.lanes[env.world.ego_lane]
            if stop is None and plan.reason == "stop" and lane.stop_id >= 0:
                s, _ = lane.project(env.world.ego.position)
                if 9.0 < lane.length - s < 13.0:
                    stop = {**obs, **p}
            obs, _, term, trunc, info = env.step(env.expert.control(plan))
            if term or trunc:
                break
        if red is not None and stop is not None:
            return red, stop
    raise RuntimeError("no frame with a red light, a pedestrian and vehicles in view was found")


def row(frame: dict, height: int = 192) -> np.ndarray:
    def up(img, nearest=True):
        w = int(round(img.shape[1] * height / img.shape[0]))
        return cv2.resize(img, (w, height), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR)

    depth = np.clip(frame["depth_front"].astype(np.float32), 0, 60) / 60
    depth_rgb = (cv2.applyColorMap((255 * (1 - depth)).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1])
    panels = [up(frame["rgb"]), up(SEG_COLORS[frame["seg_front"]]), up(depth_rgb),
              bev_panel(frame["lidar_bev"], None, height), up(SEG_COLORS[frame["seg_bev"]])]
    gap = np.full((height, 6, 3), 255, np.uint8)
    return np.concatenate([x for p in panels for x in (p, gap)][:-1], axis=1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", default="dense")
    ap.add_argument("--out", default="docs/sensors.png")
    a = ap.parse_args()
    red, stop = find_frames(a.suite)
    rows = [row(red), row(stop)]
    width = max(r.shape[1] for r in rows)
    labels = "camera RGB | front semantics | depth | LiDAR BEV (2 bins) | BEV semantics"
    header = np.full((26, width, 3), 255, np.uint8)
    cv2.putText(header, labels, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    sep = np.full((6, width, 3), 255, np.uint8)
    img = np.concatenate([header, rows[0], sep, rows[1]], axis=0)
    cv2.imwrite(a.out, img[..., ::-1])
    print(f"wrote {a.out} {img.shape[1]}x{img.shape[0]}")


if __name__ == "__main__":
    main()
