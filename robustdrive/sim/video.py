"""Frames for people to look at: camera, BEV and a route map side by side, with the episode's
state written on them. Used by ``TownEnv.render`` and ``robustdrive render``."""

from __future__ import annotations

import cv2
import numpy as np

PANEL_H = 240
SEG_COLORS = np.array([[80, 80, 80], [160, 200, 140], [230, 60, 60], [60, 90, 200]], np.uint8)


def bev_panel(lidar_bev: np.ndarray, seg_bev: np.ndarray | None, size: int = PANEL_H) -> np.ndarray:
    """LiDAR histogram (ground green, above-ground white) over the BEV semantics, ego at the bottom."""
    base = SEG_COLORS[seg_bev] // 2 if seg_bev is not None else np.zeros((*lidar_bev.shape[1:], 3), np.uint8)
    img = base.astype(np.float32)
    img[..., 1] += 160 * lidar_bev[0]
    img += 255 * lidar_bev[1][..., None]
    img = np.clip(img, 0, 255).astype(np.uint8)
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST)
    cv2.rectangle(img, (size // 2 - 4, size - 12), (size // 2 + 4, size - 1), (255, 255, 0), -1)
    return img


def map_panel(env, size: int = PANEL_H, window_m: float = 120.0, waypoints: np.ndarray | None = None) -> np.ndarray:
    """Top-down map around the ego: ground raster, route, vehicles, pedestrians, light states."""
    w = env.world
    ground = w.town.ground
    res = ground.resolution_m
    ox, oy = ground.origin_xy
    c = (w.ego.position - (ox, oy)) / res
    half = window_m / 2 / res
    m = cv2.getAffineTransform(np.float32([c - half, c + [half, -half], c + half]), np.float32([[0, 0], [size, 0], [size, size]]))
    img = cv2.warpAffine(ground.rgb, m, (size, size), flags=cv2.INTER_AREA, borderValue=(86, 125, 70))
    scale = size / window_m

    def px(xy):
        xy = np.asarray(xy, float).reshape(-1, 2)
        return np.round((xy - w.ego.position) * scale + size / 2).astype(np.int32)

    cv2.polylines(img, [px(w.path.points).reshape(-1, 1, 2)], False, (60, 160, 255), 2)
    from robustdrive.sim.actors import LIGHT_COLORS

    for light in w.signals.lights:
        col = LIGHT_COLORS[w.signals.light_state(light.id, w.time)]
        x, y, _ = light.heads[0]
        cv2.circle(img, tuple(px([x, y])[0]), 3, col, -1)
    veh = w.traffic.vehicles
    for corners in (w.traffic.vehicle_corners() if len(veh) else []):
        cv2.fillPoly(img, [px(corners).reshape(-1, 1, 2)], (240, 240, 240))
    for p in px(w.walkers.xy):
        cv2.circle(img, tuple(p), 2, (255, 80, 60), -1)
    cv2.fillPoly(img, [px(w.ego.corners()).reshape(-1, 1, 2)], (255, 220, 0))
    if waypoints is not None:
        from robustdrive.sim.geometry import ego_to_world

        for p in px(ego_to_world(waypoints, w.ego.position, w.ego.heading)):
            cv2.circle(img, tuple(p), 2, (0, 255, 255), -1)
    for e in env.events:
        data = e.data if hasattr(e, "data") else e.get("data")
        if data and "x" in data:
            cv2.drawMarker(img, tuple(px([data["x"], data["y"]])[0]), (255, 0, 255), cv2.MARKER_TILTED_CROSS, 10, 2)
    return img


def compose_frame(env, rgb: np.ndarray | None = None, lidar_bev: np.ndarray | None = None, seg_bev: np.ndarray | None = None,
                  waypoints: np.ndarray | None = None, title: str = "", predicted: np.ndarray | None = None) -> np.ndarray:
    """One video frame: [camera | BEV | map] with a status line; ``waypoints`` (the expert's,
    yellow) and ``predicted`` (a policy's, red) are drawn on the camera."""
    w = env.world
    if rgb is None or lidar_bev is None:
        shot = env.sensors.render(w.ego.position, w.ego.heading, w.dynamic_render_boxes()) if env.sensors else {}
        rgb = shot.get("rgb", np.zeros((64, 160, 3), np.uint8)) if rgb is None else rgb
        lidar_bev = shot.get("lidar_bev", np.zeros((2, 64, 64), np.float32)) if lidar_bev is None else lidar_bev
        seg_bev = shot.get("seg_bev") if seg_bev is None else seg_bev
    cam_w = int(round(rgb.shape[1] * PANEL_H / rgb.shape[0]))
    cam = cv2.resize(rgb, (cam_w, PANEL_H), interpolation=cv2.INTER_NEAREST)
    if waypoints is not None:
        _draw_waypoints_on_camera(cam, waypoints, env.sensor_cfg, PANEL_H / rgb.shape[0])
    if predicted is not None:
        _draw_waypoints_on_camera(cam, predicted, env.sensor_cfg, PANEL_H / rgb.shape[0], color=(255, 40, 40))
    frame = np.concatenate([cam, bev_panel(lidar_bev, seg_bev), map_panel(env, waypoints=waypoints)], axis=1)
    status = np.zeros((28, frame.shape[1], 3), np.uint8)
    text = f"{title}  t={w.time:5.1f}s  v={w.ego.speed:4.1f}m/s  RC={env.criteria.route_completion_percent():5.1f}%  events={len(env.events)}"
    cv2.putText(status, text, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([frame, status], axis=0)


def _draw_waypoints_on_camera(cam: np.ndarray, waypoints: np.ndarray, cfg, scale: float,
                              color: tuple[int, int, int] = (255, 255, 0)) -> None:
    """Project ego-frame ground waypoints into the (upscaled) RGB camera image."""
    f = (cfg.camera_width_px / 2) / np.tan(np.radians(cfg.camera_fov_deg) / 2)
    for x, y in np.asarray(waypoints, float):
        depth = x - cfg.camera_x_m
        if depth < 0.5:
            continue
        u = cfg.camera_width_px / 2 - f * y / depth
        v = cfg.camera_height_px / 2 + f * cfg.camera_z_m / depth
        cv2.circle(cam, (int(u * scale), int(v * scale)), 4, color, -1)


def write_video(path: str, frames: list[np.ndarray], fps: int = 10) -> None:
    """Write RGB frames to an MP4 (H.264 through imageio-ffmpeg)."""
    import imageio.v2 as imageio

    with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=8) as writer:
        for f in frames:
            writer.append_data(f)
