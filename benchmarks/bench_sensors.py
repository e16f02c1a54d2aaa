"""Sensor rendering speed on a synthetic town; prints one JSON line of milliseconds per frame.

The scene is a 600 x 600 m ground raster at 0.25 m/px (a grid of roads with sidewalks), about
300 static boxes (buildings, poles, traffic-light heads, stop signs) and 60 dynamic vehicles; the
ego drives 200 policy frames along a road. OpenCV is pinned to one thread, as in a worker;
for a strict one-core figure also pin the process (``taskset -c 0``).

    python benchmarks/bench_sensors.py [--frames N]     (with robustdrive installed, or PYTHONPATH=.)
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import cv2
import numpy as np

from robustdrive.sim.boxes import CLS_DRIVABLE, CLS_NON_DRIVABLE, CLS_OBJECT, CLS_OTHER, SHAPE_OCTAGON, Boxes
from robustdrive.sim.sensors import GroundMap, SensorConfig, SensorSuite

SIZE_M = 600.0  # town extent, m
RES_M = 0.25  # raster resolution, m/px
BLOCK_M = 100.0  # road spacing, m
ROAD_HALF_M = 7.0  # half-width of a road, m
WALK_M = 3.0  # sidewalk width, m


def make_ground() -> GroundMap:
    """Roads every BLOCK_M in x and y with sidewalks; verge elsewhere."""
    n = int(SIZE_M / RES_M)
    c = (np.arange(n) + 0.5) * RES_M
    off = np.abs(c % BLOCK_M - BLOCK_M / 2)  # distance to the nearest road axis (x, y = 50, 150, ...)
    road = (off[:, None] < ROAD_HALF_M) | (off[None, :] < ROAD_HALF_M)
    walk = (off[:, None] < ROAD_HALF_M + WALK_M) | (off[None, :] < ROAD_HALF_M + WALK_M)
    classes = np.where(road, CLS_DRIVABLE, np.where(walk, CLS_NON_DRIVABLE, CLS_OTHER))
    ground = GroundMap.from_classes(classes.astype(np.uint8), (0.0, 0.0), RES_M)
    centre_line = ((off[:, None] < 0.15) | (off[None, :] < 0.15)) & road
    ground.rgb[centre_line] = (220, 210, 120)
    return ground


def make_static(rng: np.random.Generator) -> Boxes:
    """Buildings inside the blocks, and poles, light heads and stop signs at the junctions."""
    parts = []
    blocks = np.arange(BLOCK_M / 2, SIZE_M, BLOCK_M)
    for bx in blocks[:-1]:
        for by in blocks[:-1]:
            k = 8
            xy = np.array([bx, by]) + BLOCK_M / 2 + rng.uniform(-20, 20, (k, 2))
            parts.append(Boxes.build(xy, rng.uniform(-0.1, 0.1, k), rng.uniform(12, 30, k),
                                     rng.uniform(10, 25, k), rng.uniform(6, 25, k),
                                     color=rng.integers(90, 200, (k, 3)), cls=CLS_OTHER))
    jx, jy = np.meshgrid(blocks, blocks)
    j = np.stack([jx.ravel(), jy.ravel()], -1)
    corner = j + ROAD_HALF_M + 1.0
    parts.append(Boxes.build(corner, 0.0, 0.3, 0.3, 5.0, color=(60, 60, 60), cls=CLS_OTHER))
    parts.append(Boxes.build(corner - [0, 3.0], 0.0, 0.4, 0.4, 1.0, z0=4.5, color=(255, 30, 20),
                             cls=CLS_OTHER, emissive=True))
    parts.append(Boxes.build(j - ROAD_HALF_M - 1.0, np.pi, 0.05, 0.8, 0.8, z0=1.6, color=(200, 20, 20),
                             cls=CLS_OTHER, shape=SHAPE_OCTAGON))
    return Boxes.concat(*parts)


def make_dynamic(rng: np.random.Generator, n: int, ego_y: float) -> Boxes:
    """Vehicles on the road the ego drives along (half of them) and elsewhere on the grid."""
    near = n // 2
    x = np.concatenate([rng.uniform(60, 260, near), rng.uniform(0, SIZE_M, n - near)])
    roads = np.arange(BLOCK_M / 2, SIZE_M, BLOCK_M)
    y = np.concatenate([ego_y + rng.choice([-3.5, 3.5], near), rng.choice(roads, n - near)])
    return Boxes.build(np.stack([x, y], -1), rng.choice([0.0, np.pi], n), 4.5, 2.0, 1.6,
                       color=rng.integers(20, 230, (n, 3)), cls=CLS_OBJECT)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    ground = make_ground()
    static = make_static(rng)
    ego_y = 2 * BLOCK_M + BLOCK_M / 2 + 1.75
    dynamic = make_dynamic(rng, 60, ego_y)
    suite = SensorSuite(SensorConfig(), ground, static)
    poses = [(np.array([50.0 + 0.6 * i, ego_y]), 0.02 * np.sin(0.05 * i)) for i in range(args.frames)]

    def per_frame_ms(fn: Callable[..., object]) -> float:
        fn(*poses[0], dynamic)
        t0 = time.perf_counter()
        for xy, h in poses:
            fn(xy, h, dynamic)
        return 1000 * (time.perf_counter() - t0) / len(poses)

    print(json.dumps({
        "camera_ms": round(per_frame_ms(suite.render_camera), 3),
        "lidar_ms": round(per_frame_ms(suite.render_lidar), 3),
        "bev_ms": round(per_frame_ms(suite.render_seg_bev), 3),
        "total_ms": round(per_frame_ms(suite.render), 3),
        "frames": args.frames,
        "static_boxes": len(static),
        "dynamic_boxes": len(dynamic),
        "raster_px": list(ground.classes.shape),
        "cv2_threads": cv2.getNumThreads(),
    }))


if __name__ == "__main__":
    main()
