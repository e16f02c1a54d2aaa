"""Behaviour of the sensor renderer: geometry, frames, classes, colours and robustness."""

from __future__ import annotations

import json

import numpy as np
import pytest

from robustdrive.sim.boxes import CLS_DRIVABLE, CLS_NON_DRIVABLE, CLS_OBJECT, CLS_OTHER, SHAPE_OCTAGON, Boxes
from robustdrive.sim.geometry import ego_to_world, world_to_ego
from robustdrive.sim.sensors import SKY_DEPTH_M, GroundMap, SensorConfig, SensorSuite

CFG = SensorConfig()
H, W = CFG.camera_height_px, CFG.camera_width_px
HB, WB = CFG.bev_height_px, CFG.bev_width_px


def road_ground(ego_xy: tuple[float, float] = (0.0, 0.0), heading: float = 0.0,
                res: float = 0.5, half_m: float = 100.0) -> GroundMap:
    """A drivable stripe |y_ego| < 3.5 along the ego's heading, class 3 for 4 < y_ego < 8 (left)."""
    n = int(2 * half_m / res)
    origin = (ego_xy[0] - half_m, ego_xy[1] - half_m)
    c = (np.arange(n) + 0.5) * res
    world = np.stack(np.meshgrid(origin[0] + c, origin[1] + c, indexing="xy"), axis=-1)
    lat = world_to_ego(world, np.asarray(ego_xy), heading)[..., 1]
    classes = np.full((n, n), CLS_NON_DRIVABLE, dtype=np.uint8)
    classes[np.abs(lat) < 3.5] = CLS_DRIVABLE
    classes[(lat > 4) & (lat < 8)] = CLS_OTHER
    return GroundMap.from_classes(classes, origin, res)


def boxes_at_ego(ego_xy: tuple[float, float], heading: float, ego_centres: list, **kw: object) -> Boxes:
    """Boxes whose centres are given in the ego frame, aligned with the ego."""
    xy = ego_to_world(np.asarray(ego_centres, dtype=np.float64), np.asarray(ego_xy), heading)
    return Boxes.build(xy, heading, **kw)


def car(ego_xy: tuple[float, float], heading: float, centre: tuple[float, float], **kw: object) -> Boxes:
    """A 4 x 2 x 1.6 m vehicle (class 2) aligned with the ego, centre in the ego frame."""
    args = dict(length=4.0, width=2.0, height=1.6, cls=CLS_OBJECT, color=(30, 60, 200))
    args.update(kw)
    return boxes_at_ego(ego_xy, heading, [centre], **args)


def bev_index(x: float, y: float) -> tuple[int, int]:
    """BEV (row, col) of an ego-frame point, as DESIGN §3."""
    return (int(np.floor((CFG.bev_forward_m - x) * HB / CFG.bev_forward_m)),
            int(np.floor((CFG.bev_lateral_m - y) * WB / (2 * CFG.bev_lateral_m))))


def object_pixels(out: dict, ground: GroundMap, ego: tuple[float, float], heading: float) -> np.ndarray:
    """Camera pixels that boxes changed, against the same view of the bare ground."""
    bare = SensorSuite(CFG, ground, Boxes.empty()).render(ego, heading)
    return (out["depth_front"] != bare["depth_front"]) | (out["seg_front"] != bare["seg_front"])


def test_keys_shapes_dtypes_and_ranges():
    rng = np.random.default_rng(0)
    ground = road_ground()
    static = Boxes.build(rng.uniform(-40, 40, (30, 2)), rng.uniform(-3, 3, 30), rng.uniform(1, 12, 30),
                         rng.uniform(1, 12, 30), rng.uniform(1, 15, 30), z0=rng.uniform(0, 2, 30),
                         color=rng.integers(0, 256, (30, 3)), cls=rng.integers(0, 4, 30),
                         shape=rng.integers(0, 2, 30), emissive=rng.integers(0, 2, 30).astype(bool))
    out = SensorSuite(CFG, ground, static).render((0.0, 0.0), 0.3, car((0, 0), 0.3, (12, -2)))
    assert set(out) == {"rgb", "seg_front", "depth_front", "lidar_bev", "seg_bev"}
    assert out["rgb"].shape == (H, W, 3) and out["rgb"].dtype == np.uint8
    assert out["seg_front"].shape == (H, W) and out["seg_front"].dtype == np.uint8
    assert out["depth_front"].shape == (H, W) and out["depth_front"].dtype == np.float16
    assert out["lidar_bev"].shape == (2, HB, WB) and out["lidar_bev"].dtype == np.float32
    assert out["seg_bev"].shape == (HB, WB) and out["seg_bev"].dtype == np.uint8
    assert out["seg_front"].max() <= 3 and out["seg_bev"].max() <= 3
    depth = out["depth_front"].astype(np.float32)
    assert np.isfinite(depth).all() and depth.min() > 0 and depth.max() <= SKY_DEPTH_M
    lidar = out["lidar_bev"]
    assert lidar.min() >= 0 and lidar.max() <= 1
    np.testing.assert_allclose(lidar * CFG.lidar_clip_count, np.rint(lidar * CFG.lidar_clip_count), atol=1e-6)


def test_sensors_can_be_switched_off():
    ground = road_ground()
    cam_only = SensorSuite(SensorConfig(render_lidar=False, render_seg_bev=False), ground, Boxes.empty())
    assert set(cam_only.render((0, 0), 0.0)) == {"rgb", "seg_front", "depth_front"}
    lidar_only = SensorSuite(SensorConfig(render_camera=False, render_seg_bev=False), ground, Boxes.empty())
    assert set(lidar_only.render((0, 0), 0.0)) == {"lidar_bev"}


def test_config_json_round_trip_and_unknown_keys():
    cfg = SensorConfig(camera_width_px=128, lidar_channels=16, render_lidar=False)
    assert SensorConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown"):
        SensorConfig.from_dict({"camera_widht_px": 3})
    with pytest.raises(ValueError):
        SensorConfig(camera_fov_deg=190)


def test_boxes_concat_empty_and_len():
    a = Boxes.build([[0, 0], [1, 1]], 0.0, 1.0, 1.0, 1.0)
    b = Boxes.build([[5, 5]], 0.5, 2.0, 2.0, 2.0, cls=CLS_OBJECT)
    both = Boxes.concat(a, Boxes.empty(), b)
    assert len(both) == 3 and len(Boxes.empty()) == 0 and len(Boxes.concat()) == 0
    assert both.cls.tolist() == [CLS_OTHER, CLS_OTHER, CLS_OBJECT]
    np.testing.assert_array_equal(both.xy[2], [5, 5])


@pytest.mark.parametrize("as_static", [False, True])
def test_vehicle_straight_ahead(as_static):
    ego, heading = (3.0, -4.0), 0.0
    vehicle = car(ego, heading, (17.0, 0.0))  # rear face 15 m ahead of the ego centre
    suite = SensorSuite(CFG, road_ground(ego, heading), vehicle if as_static else Boxes.empty())
    out = suite.render(ego, heading, Boxes.empty() if as_static else vehicle)

    obj = out["seg_front"] == CLS_OBJECT
    cols = np.flatnonzero(obj.any(axis=0))
    assert len(cols) and abs(cols.mean() - (W - 1) / 2) < 1.5 and cols.min() > W / 2 - 12
    rear = np.median(out["depth_front"][obj].astype(np.float32))
    assert abs(rear - (15.0 - CFG.camera_x_m)) < 1.5

    seg_bev = out["seg_bev"]
    r0, c0 = bev_index(18.9, 0.9)
    r1, c1 = bev_index(15.1, -0.9)
    assert (seg_bev[r0:r1 + 1, c0:c1 + 1] == CLS_OBJECT).all()
    assert (seg_bev == CLS_OBJECT).sum() == (r1 - r0 + 1) * (c1 - c0 + 1)

    high = out["lidar_bev"][1]
    rows, cols = np.nonzero(high)
    assert len(rows) > 0
    rr, cc = bev_index(15.0, 0.0)
    assert rows.min() >= rr - 2 and rows.max() <= rr + 1  # the rear face, seen from behind
    assert cols.min() >= bev_index(0, 1.1)[1] and cols.max() <= bev_index(0, -1.1)[1]
    ground = out["lidar_bev"][0]
    rs, cs = bev_index(25.0, 0.0)
    assert ground[rs - 3:rs + 3, cs - 1:cs + 1].sum() == 0  # the vehicle's shadow
    assert ground[bev_index(10.0, 0.0)[0] - 3:bev_index(10.0, 0.0)[0] + 3].sum() > 0


def test_box_on_the_left_with_rotated_ego():
    ego, heading = (37.0, -12.0), 0.9
    out = SensorSuite(CFG, road_ground(ego, heading), Boxes.empty()).render(
        ego, heading, car(ego, heading, (12.0, 10.0)))
    cols = np.flatnonzero((out["seg_front"] == CLS_OBJECT).any(axis=0))
    assert len(cols) and cols.max() < W / 2
    r, c = np.nonzero(out["seg_bev"] == CLS_OBJECT)
    assert len(c) and c.max() < WB / 2
    rr, cc = bev_index(12.0, 10.0)
    assert abs(r.mean() - rr) <= 1 and abs(c.mean() - cc) <= 1
    r, c = np.nonzero(out["lidar_bev"][1])
    assert len(c) and c.max() < WB / 2 and r.min() >= bev_index(14.5, 0)[0]


def test_ground_stripe_and_left_verge_in_camera_and_bev():
    ego, heading = (-20.0, 35.0), -2.2
    out = SensorSuite(CFG, road_ground(ego, heading), Boxes.empty()).render(ego, heading)
    seg = out["seg_front"]
    assert (seg[-4:, W // 2 - 8:W // 2 + 8] == CLS_DRIVABLE).all()
    assert (seg[-2:, :3] == CLS_OTHER).all()  # left verge, bottom-left corner
    assert (seg[-2:, -3:] == CLS_NON_DRIVABLE).all()
    assert (seg[:H // 2] == CLS_OTHER).all()  # sky
    bev = out["seg_bev"]
    assert (bev[:, bev_index(0, 3.0)[1] + 1:bev_index(0, -3.0)[1]] == CLS_DRIVABLE).all()
    assert (bev[:, bev_index(0, 7.5)[1]:bev_index(0, 4.5)[1]] == CLS_OTHER).all()
    assert (bev[:, bev_index(0, -4.5)[1]:] == CLS_NON_DRIVABLE).all()
    lidar = out["lidar_bev"]
    assert lidar[1].sum() == 0 and lidar[0].sum() > 0
    depth = out["depth_front"].astype(np.float32)
    assert np.all(np.diff(depth[H // 2 + 2:, W // 2]) < 0)  # ground comes closer row by row


def test_emissive_red_lamp_is_saturated():
    ego, heading = (0.0, 0.0), 0.4
    lamp = boxes_at_ego(ego, heading, [(10.0, 0.0)], length=0.8, width=0.8, height=1.0, z0=2.0,
                        color=(255, 0, 0), cls=CLS_OTHER, emissive=True)
    ground = road_ground(ego, heading)
    out = SensorSuite(CFG, ground, lamp).render(ego, heading)
    px = out["rgb"][object_pixels(out, ground, ego, heading)]
    assert len(px) >= 4
    assert (px[:, 0] > 200).all() and (px[:, 1] < 60).all() and (px[:, 2] < 60).all()


def test_stop_sign_octagon_is_red_from_the_front_only():
    ego, heading = (5.0, 5.0), -0.6
    def sign(yaw):
        xy = ego_to_world(np.array([[7.0, 0.0]]), np.asarray(ego), heading)
        return Boxes.build(xy, yaw, 0.05, 1.5, 1.5, z0=1.0, color=(200, 20, 20), cls=CLS_OTHER,
                           shape=SHAPE_OCTAGON)
    ground = road_ground(ego, heading)
    facing = SensorSuite(CFG, ground, sign(heading + np.pi)).render(ego, heading)
    mask = object_pixels(facing, ground, ego, heading)
    px = facing["rgb"][mask].astype(int)
    assert len(px) > 50
    assert (px[:, 0] > 100).all() and (px[:, 0] > 2 * px[:, 1]).all() and (px[:, 0] > 2 * px[:, 2]).all()
    rows, cols = np.nonzero(mask)
    box = mask[rows.min():rows.max() + 1, cols.min():cols.max() + 1]
    assert box[box.shape[0] // 2, box.shape[1] // 2]
    assert not (box[0, 0] or box[0, -1] or box[-1, 0] or box[-1, -1])  # cut corners: an octagon
    away = SensorSuite(CFG, ground, sign(heading)).render(ego, heading)
    px = away["rgb"][object_pixels(away, ground, ego, heading)].astype(int)
    assert len(px) > 50 and (np.abs(px[:, 0] - px[:, 1]) < 30).all()  # grey back


def test_wall_crossing_the_camera_plane_is_clipped_not_garbage():
    ego, heading = (0.0, 0.0), 0.0
    wall = boxes_at_ego(ego, heading, [(10.0, 6.0)], length=60.0, width=10.0, height=8.0,
                        color=(180, 160, 120), cls=CLS_OTHER)  # near face at y_ego = 1, x -20..40
    out = SensorSuite(CFG, road_ground(ego, heading), wall).render(ego, heading)
    depth = out["depth_front"].astype(np.float32)
    assert np.isfinite(depth).all() and depth.min() > 0
    seg = out["seg_front"]
    assert (seg[H // 2 + 2:, :5] == CLS_OTHER).all()  # the wall fills the left edge to the bottom
    assert (seg[H // 2 + 4:, W // 2:] != CLS_OTHER).all()  # nothing of it on the right
    # per-pixel depth on the wall plane y_ego = 1: z = 1 / (-xn) along each column
    xn = (np.arange(W) + 0.5 - W / 2) / ((W / 2) / np.tan(np.radians(CFG.camera_fov_deg / 2)))
    for row in (H // 2 + 3, H - 1):
        cols = np.flatnonzero((seg[row] == CLS_OTHER) & (depth[row] < 50))[:-2]  # not the far end
        assert len(cols) > 10
        err = np.abs(depth[row, cols] / (1.0 / -xn[cols]) - 1)
        assert err.max() < 0.05 and (err < 0.01).mean() > 0.9  # edge pixels are partly covered


def test_nearer_box_hides_farther_box():
    ego, heading = (10.0, -3.0), 2.5
    ground = road_ground(ego, heading)
    near = car(ego, heading, (10.0, 0.0))
    wall = boxes_at_ego(ego, heading, [(30.0, 0.0)], length=1.0, width=30.0, height=10.0,
                        color=(200, 200, 200), cls=CLS_OTHER)
    for static, dynamic in ((Boxes.concat(near, wall), Boxes.empty()), (wall, near)):
        out = SensorSuite(CFG, ground, static).render(ego, heading, dynamic)
        seg, depth = out["seg_front"], out["depth_front"].astype(np.float32)
        rows, cols = np.nonzero(seg == CLS_OBJECT)
        assert len(rows) > 20 and np.median(depth[rows, cols]) < 12
        behind = depth[H // 2 - 10:H // 2 + 4, W // 2 - 20:W // 2 + 20]  # the wall around the car
        assert (seg[H // 2 - 10:H // 2, W // 2 - 20:W // 2 + 20] == CLS_OTHER).all()
        assert (np.abs(behind[behind > 12] - (29.5 - CFG.camera_x_m)) < 0.3).all()
        assert (behind > 12).mean() > 0.5


def test_building_around_the_area_behind_the_camera():
    ego, heading = (50.0, 50.0), 1.0
    # the first surrounds the ego (its front face is just behind the camera), the second runs
    # along the left from behind the ego to 25 m ahead
    building = boxes_at_ego(ego, heading, [(-14.0, 0.0), (-5.0, 14.0)], length=[30.0, 60.0],
                            width=[40.0, 20.0], height=[12.0, 20.0], color=(150, 120, 100))
    suite = SensorSuite(CFG, road_ground(ego, heading), building)
    out = suite.render(ego, heading)
    assert np.isfinite(out["depth_front"].astype(np.float32)).all()
    assert out["rgb"].shape == (H, W, 3)
    assert (out["seg_front"][-3:, W // 2] == CLS_DRIVABLE).all()  # the road ahead is still visible
    assert (out["seg_front"][H // 2:, :4] == CLS_OTHER).all()  # the side building, partly behind
    out2 = suite.render(ego, heading)
    for k in out:
        np.testing.assert_array_equal(out[k], out2[k])


def test_pitch_down_moves_the_horizon_up():
    ground = road_ground()
    flat = SensorSuite(CFG, ground, Boxes.empty()).render((0, 0), 0.0)
    down = SensorSuite(SensorConfig(camera_pitch_deg=10.0), ground, Boxes.empty()).render((0, 0), 0.0)

    def sky(obs: dict) -> int:
        return int((obs["depth_front"][:, W // 2].astype(np.float32) == SKY_DEPTH_M).sum())

    assert sky(down) < sky(flat)
    assert (down["seg_front"][-3:, W // 2] == CLS_DRIVABLE).all()


def test_far_boxes_are_not_drawn_but_grid_finds_near_ones():
    ego, heading = (0.0, 0.0), 0.0
    boxes = boxes_at_ego(ego, heading, [(75.0, 0.0), (20.0, 0.0)], length=2.0, width=6.0, height=12.0,
                         cls=CLS_OTHER, color=(0, 200, 0))
    ground = road_ground(ego, heading, half_m=150.0)
    far_only = SensorSuite(CFG, ground, boxes.take([0])).render(ego, heading)
    assert not object_pixels(far_only, ground, ego, heading).any()
    assert object_pixels(SensorSuite(CFG, ground, boxes).render(ego, heading), ground, ego, heading).any()


def test_lidar_sees_roofs_and_passes_under_overhead_boxes():
    ego, heading = (4.0, 4.0), -1.2
    ground = road_ground(ego, heading)

    def lidar(z0):
        box = boxes_at_ego(ego, heading, [(13.0, 0.0)], length=10.0, width=3.0, height=1.0, z0=z0,
                           cls=CLS_OTHER)
        return SensorSuite(CFG, ground, Boxes.empty()).render(ego, heading, box)["lidar_bev"]

    low, high = lidar(0.0), lidar(3.5)
    behind = slice(bev_index(30.0, 0)[0], bev_index(19.0, 0)[0])
    centre = slice(bev_index(0, 1.0)[1], bev_index(0, -1.0)[1])
    for bev in (low, high):  # roof hits (low box) and underside hits (raised box) along its length
        rows = np.flatnonzero(bev[1].any(axis=1))
        assert rows.min() <= bev_index(14.0, 0)[0] and rows.max() >= bev_index(9.0, 0)[0]
        assert rows.min() >= bev_index(18.5, 0)[0] - 1 and rows.max() <= bev_index(8.0, 0)[0] + 1
    assert low[0][behind, centre].sum() == 0  # the low box shadows the ground behind it
    assert high[0][behind, centre].sum() > 0  # rays pass under the raised one


@pytest.mark.parametrize("pitch_deg", [0.0, 12.0])
def test_culling_boxes_out_of_view_leaves_the_image_unchanged(monkeypatch, pitch_deg):
    """A ring of small boxes and stop-sign plates all around the ego, a degree apart (some straddling
    the edges of the view, some behind the camera), and two walls beside it reaching from behind the
    camera into view: the per-box cull drops most faces, and the image, semantics and depth are those
    of the unculled mesh (a view narrowed by 4 px, or a near test on the centre alone, fails)."""
    cfg = SensorConfig(camera_pitch_deg=pitch_deg)
    ego, heading = (3.0, -2.0), 0.4
    ang = np.radians(np.arange(0, 360, 1.0))
    dist = np.tile([6.0, 10.0, 15.0, 24.0], len(ang) // 4)
    centres = np.stack([dist * np.cos(ang), dist * np.sin(ang)], axis=-1)  # small boxes at camera height
    static = Boxes.concat(boxes_at_ego(ego, heading, centres[::2], length=0.4, width=0.4, height=0.4, z0=1.8, color=(200, 90, 40)),
                          boxes_at_ego(ego, heading, [[0.0, 2.5], [0.5, -2.5]], length=6.0, width=0.5, height=1.0))  # centre
    # behind the camera, front end in view: clipped at the near plane
    dynamic = Boxes.concat(boxes_at_ego(ego, heading, centres[1::2], length=0.5, width=0.3, height=0.3, z0=1.8, cls=CLS_OBJECT),
                           boxes_at_ego(ego, heading, centres[1::4] * 0.8, length=0.05, width=0.4, height=0.4,
                                        z0=1.5, shape=SHAPE_OCTAGON, color=(200, 20, 20)))
    suite = SensorSuite(cfg, road_ground(ego, heading), static)
    fr = suite._frame(ego, heading, dynamic, True, False)
    culled_faces = len(suite._camera_mesh(fr).verts)
    culled = suite.render_camera(ego, heading, dynamic)
    monkeypatch.setattr(SensorSuite, "_in_view", lambda self, fr, xy, z, r: np.ones(len(xy), bool))
    assert culled_faces < 0.6 * len(suite._camera_mesh(fr).verts)
    full = suite.render_camera(ego, heading, dynamic)
    assert (full[1] != CLS_NON_DRIVABLE).any()
    for a, b in zip(culled, full):
        assert np.array_equal(a, b)


def test_boxes_too_small_to_tile_get_the_faces_the_general_tiling_gives_them():
    """Every moving box is shorter than a tile: its faces are built without the tiling arithmetic,
    and must be the same doubles as when a long box beside it sends the build through the tiling."""
    from robustdrive.sim.sensors import _build_mesh

    rng = np.random.default_rng(0)
    for _ in range(50):
        n = int(rng.integers(1, 30))
        small = Boxes.build(rng.uniform(-300, 300, (n, 2)), rng.uniform(-4, 4, n), rng.uniform(0.05, 7.9, n),
                            rng.uniform(0.05, 7.9, n), rng.uniform(0.05, 7.9, n), z0=rng.uniform(0, 5, n),
                            color=rng.integers(0, 255, (n, 3)))
        alone = _build_mesh(small)
        tiled = _build_mesh(Boxes.concat(small, Boxes.build([[0.0, 0.0]], 0.0, 20.0, 1.0, 1.0)))
        assert len(tiled.verts) > len(alone.verts)
        mine = tiled.box < n
        for name in ("verts", "nvert", "normal", "centre", "color", "cls", "box"):
            assert np.array_equal(getattr(alone, name), getattr(tiled, name)[mine]), name
