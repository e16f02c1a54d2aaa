"""Sensor renderer: front camera (RGB, semantics, depth), BEV LiDAR histogram, top-down semantics.

Everything is drawn with OpenCV and numpy so one frame costs a few milliseconds on one CPU core
(DESIGN §4 "Sensors"):

* the camera warps a top-down raster of the static town onto the ground plane with one
  homography, paints sky and haze above it, then draws boxes as flat-shaded polygons back to
  front; the same pass writes semantics and per-pixel depth;
* the LiDAR casts vectorised rays against box volumes and the ground and histograms the hits into
  the BEV grid of DESIGN §3;
* the top-down semantics warp the same raster into the BEV grid and draw object footprints on top.

Frames: inputs are in the world frame (x right, y down, heading ``h`` along ``(cos h, sin h)``, z
up); every world/ego conversion goes through :mod:`robustdrive.sim.geometry`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import cv2
import numpy as np

from robustdrive.sim.boxes import CLS_NON_DRIVABLE, CLS_OBJECT, CLS_OTHER, SHAPE_OCTAGON, Boxes
from robustdrive.sim.geometry import box_corners, ego_to_world, world_to_ego, wrap_angle

__all__ = ["GROUND_PALETTE", "SKY_DEPTH_M", "SensorConfig", "GroundMap", "SensorSuite"]

SKY_DEPTH_M = 1000.0  # depth written for sky pixels, m

GROUND_PALETTE = np.array(
    [[72, 72, 76], [140, 138, 132], [40, 40, 40], [86, 112, 70]], dtype=np.uint8
)  # default RGB per ground class for GroundMap.from_classes: asphalt, sidewalk, dark, verge

_NEAR_M = 0.1  # camera near plane, m
_SHIFT = 4  # sub-pixel bits for cv2 polygon filling
_TILE_M = 8.0  # faces are split into tiles at most this long, so painter's order stays right
_GRID_CELL_M = 16.0  # cell size of the static-box spatial grid, m
_SUN_WORLD = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])  # towards the sun
_AMBIENT = 0.55  # shade of faces turned away from the sun
_DIFFUSE = 0.45  # extra shade of faces facing the sun
_SKY_HORIZON = np.array([205, 222, 238], dtype=np.float64)  # RGB just above the horizon
_SKY_ZENITH = np.array([88, 138, 214], dtype=np.float64)  # RGB 45 degrees up and higher
_HAZE = np.array([196, 206, 214], dtype=np.uint8)  # RGB of ground beyond camera_ground_max_m
_PLATE_BACK = np.array([128, 128, 132], dtype=np.uint8)  # RGB of the back of an octagon plate


@dataclass(frozen=True)
class SensorConfig:
    """What the sensor suite renders and from where (DESIGN §3); serialisable to JSON."""

    camera_height_px: int = 64  # image rows, px
    camera_width_px: int = 160  # image columns, px
    camera_fov_deg: float = 100.0  # horizontal field of view, degrees
    camera_x_m: float = 1.3  # camera mount forward of the ego centre, m
    camera_z_m: float = 2.0  # camera mount height over the ground, m
    camera_pitch_deg: float = 0.0  # camera tilt, degrees (positive = looking down)
    camera_max_distance_m: float = 60.0  # boxes farther than this from the ego are not drawn, m
    camera_ground_max_m: float = 80.0  # ground deeper than this is drawn as haze, m
    bev_height_px: int = 64  # BEV rows (forward axis), px
    bev_width_px: int = 64  # BEV columns (lateral axis), px
    bev_forward_m: float = 32.0  # BEV extent ahead of the ego centre, m
    bev_lateral_m: float = 16.0  # BEV half-width to each side, m
    lidar_z_m: float = 2.5  # LiDAR height over the ground (mounted over the ego centre), m
    lidar_azimuth_rays: int = 720  # rays per revolution (360 degrees)
    lidar_channels: int = 32  # elevation channels
    lidar_min_elev_deg: float = -25.0  # lowest channel elevation, degrees
    lidar_max_elev_deg: float = 10.0  # highest channel elevation, degrees
    lidar_range_m: float = 50.0  # maximum 3-D range of a return, m
    lidar_split_z_m: float = 0.2  # returns below this height over ground go to BEV channel 0, m
    lidar_clip_count: int = 5  # returns per BEV cell are clipped here, then divided by it
    render_camera: bool = True  # produce rgb, seg_front, depth_front
    render_lidar: bool = True  # produce lidar_bev
    render_seg_bev: bool = True  # produce seg_bev

    def __post_init__(self) -> None:
        for name in ("camera_height_px", "camera_width_px", "bev_height_px", "bev_width_px",
                     "lidar_azimuth_rays", "lidar_channels", "lidar_clip_count"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"SensorConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("camera_z_m", "camera_max_distance_m", "camera_ground_max_m", "bev_forward_m",
                     "bev_lateral_m", "lidar_z_m", "lidar_range_m"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"SensorConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.camera_fov_deg < 180:
            raise ValueError(f"camera_fov_deg must be in (0, 180), got {self.camera_fov_deg}")
        if not -89 < self.camera_pitch_deg < 89:
            raise ValueError(f"camera_pitch_deg must be in (-89, 89), got {self.camera_pitch_deg}")
        if not -90 < self.lidar_min_elev_deg <= self.lidar_max_elev_deg < 90:
            raise ValueError("need -90 < lidar_min_elev_deg <= lidar_max_elev_deg < 90")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable dict of every field."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SensorConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (they would be silently lost)."""
        known = {f.name: f.type for f in fields(cls)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ValueError(f"unknown SensorConfig fields {unknown}; valid: {sorted(known)}")
        cast = {"int": int, "float": float, "bool": bool}
        return cls(**{k: cast[known[k]](v) for k, v in d.items()})


@dataclass(frozen=True, eq=False)
class GroundMap:
    """Top-down raster of the static town in the world frame: colours and ground classes.

    Pixel ``(row, col)`` has its centre at world ``x = ox + (col + 0.5) * res``,
    ``y = oy + (row + 0.5) * res``; outside the raster the ground is non-drivable.
    """

    rgb: np.ndarray  # uint8 (H, W, 3) colour
    classes: np.ndarray  # uint8 (H, W): 0 drivable, 1 non-drivable, 2 objects, 3 other
    origin_xy: tuple[float, float]  # world (x, y) of the top-left corner of pixel (0, 0), m
    resolution_m: float  # metres per pixel

    def __post_init__(self) -> None:
        rgb = np.ascontiguousarray(self.rgb, dtype=np.uint8)
        classes = np.ascontiguousarray(self.classes, dtype=np.uint8)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or classes.shape != rgb.shape[:2]:
            raise ValueError(f"GroundMap needs rgb (H, W, 3) and classes (H, W); got "
                             f"{rgb.shape} and {classes.shape}")
        if not self.resolution_m > 0:
            raise ValueError(f"GroundMap.resolution_m must be > 0, got {self.resolution_m}")
        object.__setattr__(self, "rgb", rgb)
        object.__setattr__(self, "classes", classes)
        object.__setattr__(self, "origin_xy", (float(self.origin_xy[0]), float(self.origin_xy[1])))
        object.__setattr__(self, "resolution_m", float(self.resolution_m))

    @classmethod
    def from_classes(cls, classes: np.ndarray, origin_xy: tuple[float, float], resolution_m: float,
                     palette: np.ndarray = GROUND_PALETTE) -> GroundMap:
        """A GroundMap coloured by a per-class palette (uint8 (4, 3)); paint details on ``rgb`` after."""
        classes = np.asarray(classes, dtype=np.uint8)
        return cls(np.asarray(palette, dtype=np.uint8)[classes], classes, origin_xy, resolution_m)


@dataclass
class _Mesh:
    """Planar convex faces of boxes in the world frame, grouped by owning box."""

    verts: np.ndarray  # (F, 8, 3) vertices; quads repeat their last vertex up to 8
    nvert: np.ndarray  # (F,) real vertex count (4 or 8)
    normal: np.ndarray  # (F, 3) outward unit normal
    centre: np.ndarray  # (F, 3) face centroid
    color: np.ndarray  # (F, 3) uint8 shaded colour
    cls: np.ndarray  # (F,) uint8 semantic class
    box: np.ndarray  # (F,) index of the owning box

    def take(self, idx: np.ndarray) -> _Mesh:
        return _Mesh(*(getattr(self, f.name)[idx] for f in fields(_Mesh)))


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, s + c)`` for every pair, vectorised."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.cumsum(counts) - counts
    return np.repeat(starts - offsets, counts) + np.arange(total)


def _bounding_radius(b: Boxes) -> np.ndarray:
    """Radius of the sphere about each box's centre ``(xy, z0 + height / 2)`` that holds all of
    :func:`_build_mesh`'s vertices of it (an octagon's ring is wider than its height)."""
    octagon = b.shape == SHAPE_OCTAGON
    across = np.where(octagon, b.height / (2 * math.cos(math.pi / 8)), np.hypot(b.width, b.height) / 2)
    return np.hypot(b.length / 2, across)


def _build_mesh(b: Boxes) -> _Mesh:
    """Faces of every box: six tiled sides for boxes, front and back plates for octagons."""
    parts: list[tuple[np.ndarray, ...]] = []
    box_i = np.flatnonzero(b.shape != SHAPE_OCTAGON)
    if len(box_i):
        c = box_corners(b.xy[box_i], b.yaw[box_i], b.length[box_i], b.width[box_i])
        n = len(box_i)
        z0 = b.z0[box_i]
        top = z0 + b.height[box_i]
        c3 = np.concatenate([c, np.broadcast_to(z0[:, None, None], (n, 4, 1))], axis=-1)
        up = np.zeros((n, 3))
        up[:, 2] = b.height[box_i]
        p0 = np.empty((n, 6, 3))
        eu = np.empty((n, 6, 3))
        ev = np.empty((n, 6, 3))
        for k in range(4):
            p0[:, k] = c3[:, k]
            eu[:, k] = c3[:, (k + 1) % 4] - c3[:, k]
            ev[:, k] = up
        p0[:, 4] = c3[:, 0] + up
        p0[:, 5] = c3[:, 0]
        eu[:, 4:] = (c3[:, 1] - c3[:, 0])[:, None]
        ev[:, 4:] = (c3[:, 3] - c3[:, 0])[:, None]
        box_centre = np.concatenate([b.xy[box_i], ((z0 + top) / 2)[:, None]], axis=-1)
        normal = _unit(p0 + (eu + ev) / 2 - box_centre[:, None])
        p0, eu, ev, normal = (a.reshape(-1, 3) for a in (p0, eu, ev, normal))
        owner = np.repeat(box_i, 6)
        nu = np.maximum(1, np.ceil(np.linalg.norm(eu, axis=1) / _TILE_M)).astype(np.int64)
        nv = np.maximum(1, np.ceil(np.linalg.norm(ev, axis=1) / _TILE_M)).astype(np.int64)
        if (nu == 1).all() and (nv == 1).all():  # no face to tile (every moving box): the same sums
            face = np.arange(len(p0))
            p1 = p0 + eu
            quad = np.stack([p0, p1, p1 + ev, p0 + ev], axis=1)
        else:
            face = np.repeat(np.arange(len(p0)), nu * nv)
            k = _ranges(np.zeros(len(p0), dtype=np.int64), nu * nv)
            i, j = k % nu[face], k // nu[face]
            a0, a1 = (i / nu[face])[:, None], ((i + 1) / nu[face])[:, None]
            b0, b1 = (j / nv[face])[:, None], ((j + 1) / nv[face])[:, None]
            q0, qu, qv = p0[face], eu[face], ev[face]
            quad = np.stack([q0 + a0 * qu + b0 * qv, q0 + a1 * qu + b0 * qv,
                             q0 + a1 * qu + b1 * qv, q0 + a0 * qu + b1 * qv], axis=1)
        verts = np.concatenate([quad, np.repeat(quad[:, 3:], 4, axis=1)], axis=1)
        parts.append((verts, np.full(len(face), 4), normal[face], quad.mean(axis=1),
                      owner[face], np.ones(len(face), dtype=bool)))
    oct_i = np.flatnonzero(b.shape == SHAPE_OCTAGON)
    if len(oct_i):
        yaw = b.yaw[oct_i]
        fwd = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=-1)
        lat = np.stack([-np.sin(yaw), np.cos(yaw), np.zeros_like(yaw)], axis=-1)
        h = b.height[oct_i]
        centre = np.concatenate([b.xy[oct_i], (b.z0[oct_i] + h / 2)[:, None]], axis=-1)
        radius = h / (2 * math.cos(math.pi / 8))  # flat-to-flat diameter equals the height
        ang = math.pi / 8 + np.arange(8) * math.pi / 4
        ring = radius[:, None, None] * (np.cos(ang)[None, :, None] * lat[:, None]
                                        + np.sin(ang)[None, :, None] * np.array([0.0, 0.0, 1.0]))
        half = (b.length[oct_i] / 2)[:, None] * fwd
        front = centre + half
        back = centre - half
        verts = np.concatenate([front[:, None] + ring, back[:, None] + ring[:, ::-1]])
        parts.append((verts, np.full(len(verts), 8), np.concatenate([fwd, -fwd]),
                      np.concatenate([front, back]), np.concatenate([oct_i, oct_i]),
                      np.concatenate([np.ones(len(oct_i), bool), np.zeros(len(oct_i), bool)])))
    if not parts:
        return _Mesh(np.zeros((0, 8, 3)), np.zeros(0, np.int64), np.zeros((0, 3)),
                     np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.uint8),
                     np.zeros(0, np.int64))
    verts, nvert, normal, centre, owner, is_front = (np.concatenate(p) for p in zip(*parts))
    order = np.argsort(owner, kind="stable")
    verts, nvert, normal, centre, owner, is_front = (
        a[order] for a in (verts, nvert, normal, centre, owner, is_front))
    base = np.where(is_front[:, None], b.color[owner], _PLATE_BACK).astype(np.float64)
    shade = _AMBIENT + _DIFFUSE * np.clip(normal @ _SUN_WORLD, 0.0, None)
    shade = np.where(b.emissive[owner] & is_front, 1.0, shade)
    color = np.clip(np.rint(base * shade[:, None]), 0, 255).astype(np.uint8)
    return _Mesh(verts, nvert, normal, centre, color, b.cls[owner], owner)


class _Grid:
    """Uniform spatial hash of axis-aligned footprint bounds, for nearby-box queries."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, cell_m: float) -> None:
        self.lo, self.hi, self.cell = lo, hi, cell_m
        if len(lo) == 0:
            self.origin = np.zeros(2)
            self.shape = (1, 1)
            self.start = np.zeros(2, dtype=np.int64)
            self.index = np.zeros(0, dtype=np.int64)
            return
        self.origin = lo.min(axis=0)
        i0 = np.floor((lo - self.origin) / cell_m).astype(np.int64)
        i1 = np.floor((hi - self.origin) / cell_m).astype(np.int64)
        self.shape = (int(i1[:, 0].max()) + 1, int(i1[:, 1].max()) + 1)
        span = i1 - i0 + 1
        counts = span[:, 0] * span[:, 1]
        box = np.repeat(np.arange(len(lo)), counts)
        k = _ranges(np.zeros(len(lo), dtype=np.int64), counts)
        cx = i0[box, 0] + k % span[box, 0]
        cy = i0[box, 1] + k // span[box, 0]
        cell = cx * self.shape[1] + cy
        order = np.argsort(cell, kind="stable")
        self.index = box[order]
        self.start = np.searchsorted(cell[order], np.arange(self.shape[0] * self.shape[1] + 1))

    def query(self, xy: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Indices (ascending) of boxes whose bounds lie within ``radius`` of ``xy``, and distances."""
        a = np.floor((xy - radius - self.origin) / self.cell).astype(np.int64)
        z = np.floor((xy + radius - self.origin) / self.cell).astype(np.int64)
        a = np.maximum(a, 0)
        z = np.minimum(z, np.array(self.shape) - 1)
        if len(self.index) == 0 or (z < a).any():
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        gx, gy = np.meshgrid(np.arange(a[0], z[0] + 1), np.arange(a[1], z[1] + 1), indexing="ij")
        cells = (gx * self.shape[1] + gy).ravel()
        idx = np.unique(self.index[_ranges(self.start[cells], self.start[cells + 1] - self.start[cells])])
        gap = np.maximum(np.maximum(self.lo[idx] - xy, xy - self.hi[idx]), 0.0)
        dist = np.hypot(gap[:, 0], gap[:, 1])
        keep = dist <= radius
        return idx[keep], dist[keep]


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon ``(n, 3)`` (camera frame) to ``z >= near``."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            out.append(a + (near - a[2]) / (b[2] - a[2]) * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def _inset_half_pixel(quad: np.ndarray) -> np.ndarray:
    """Move the edges of pixel-space rectangles ``(K, 4, 2)`` in by half a pixel (at most to the
    middle): OpenCV fills rounded vertices inclusively, which grows a polygon by about half a pixel
    on every side, so the inset makes the filled pixels those whose centres lie in the footprint."""
    e1 = quad[:, 1] - quad[:, 0]
    e2 = quad[:, 3] - quad[:, 0]
    n1 = np.linalg.norm(e1, axis=-1, keepdims=True)
    n2 = np.linalg.norm(e2, axis=-1, keepdims=True)
    s1 = np.minimum(0.5, n1 / 2) * e1 / np.where(n1 > 0, n1, 1.0)
    s2 = np.minimum(0.5, n2 / 2) * e2 / np.where(n2 > 0, n2, 1.0)
    sign = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    return quad + sign[None, :, :1] * s1[:, None] + sign[None, :, 1:] * s2[:, None]


def _affine_world_from_ego(ego_xy: np.ndarray, ego_heading: float) -> np.ndarray:
    """3x3 homogeneous matrix of :func:`ego_to_world` (read off the helper at three points)."""
    o, ex, ey = ego_to_world(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), ego_xy, ego_heading)
    return np.array([[ex[0] - o[0], ey[0] - o[0], o[0]],
                     [ex[1] - o[1], ey[1] - o[1], o[1]],
                     [0.0, 0.0, 1.0]])


@dataclass
class _Frame:
    """Per-frame state shared by the sensors."""

    ego_xy: np.ndarray  # (2,) world
    heading: float  # world heading, rad
    world_from_ego: np.ndarray  # 3x3
    static_idx: np.ndarray  # static boxes near the ego
    static_dist: np.ndarray  # their footprint-bound distances from the ego, m
    dynamic: Boxes  # dynamic boxes near the ego
    dynamic_dist: np.ndarray  # their centre distances minus half-diagonal, m
    bev: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None  # cached footprints


class SensorSuite:
    """Renders the sensors of :class:`SensorConfig` for one static town and any dynamic boxes.

    The static town (ground raster and static boxes) is preprocessed once; :meth:`render` then
    costs a few milliseconds per frame. ``dynamic_boxes`` must not contain the ego itself.
    """

    def __init__(self, cfg: SensorConfig, ground: GroundMap, static_boxes: Boxes | None = None) -> None:
        self.cfg = cfg
        self.ground = ground
        self.static = static_boxes if static_boxes is not None else Boxes.empty()
        self._setup_static()
        self._setup_camera()
        self._setup_bev()
        self._setup_lidar()

    # ----------------------------------------------------------------- precomputation

    def _setup_static(self) -> None:
        s = self.static
        corners = box_corners(s.xy, s.yaw, s.length, s.width) if len(s) else np.zeros((0, 4, 2))
        self._static_corners = corners
        self._grid = _Grid(corners.min(axis=1), corners.max(axis=1), _GRID_CELL_M)
        self._static_mesh = _build_mesh(s)
        self._static_face_start = np.searchsorted(self._static_mesh.box, np.arange(len(s) + 1))
        self._static_mid_z = s.z0 + s.height / 2
        self._static_radius = _bounding_radius(s)
        res = self.ground.resolution_m
        ox, oy = self.ground.origin_xy
        self._raster_from_world = np.array([[1 / res, 0, -ox / res - 0.5],
                                            [0, 1 / res, -oy / res - 0.5],
                                            [0, 0, 1.0]])
        self._border_rgb = tuple(int(v) for v in GROUND_PALETTE[CLS_NON_DRIVABLE])
        self._bev_reach = math.hypot(self.cfg.bev_forward_m, self.cfg.bev_lateral_m)

    def _setup_camera(self) -> None:
        c = self.cfg
        h, w = c.camera_height_px, c.camera_width_px
        self._fx = (w / 2) / math.tan(math.radians(c.camera_fov_deg) / 2)
        self._cx, self._cy = w / 2, h / 2
        p = math.radians(c.camera_pitch_deg)
        # rows: camera right, down, forward axes in the ego frame (x forward, y left, z up)
        self._R = np.array([[0.0, -1.0, 0.0],
                            [-math.sin(p), 0.0, -math.cos(p)],
                            [math.cos(p), 0.0, -math.sin(p)]])
        self._cam_pos = np.array([c.camera_x_m, 0.0, c.camera_z_m])
        self._xn = (np.arange(w) + 0.5 - self._cx) / self._fx
        self._yn = (np.arange(h) + 0.5 - self._cy) / self._fx
        self._xn_img = np.tile(self._xn, h)
        self._yn_img = np.repeat(self._yn, w)
        denom = math.cos(p) * self._yn + math.sin(p)  # > 0 where the row looks at the ground
        with np.errstate(divide="ignore"):
            row_depth = np.where(denom > 0, c.camera_z_m / np.where(denom > 0, denom, 1.0), np.inf)
        ground = np.flatnonzero(row_depth <= c.camera_ground_max_m)
        self._ground_row0 = int(ground[0]) if len(ground) else h
        elev = np.degrees(np.arctan2(-math.cos(p) * self._yn - math.sin(p),
                                     math.cos(p) - math.sin(p) * self._yn))
        t = np.clip(elev / 45.0, 0.0, 1.0)[:, None]
        sky = np.rint(_SKY_HORIZON * (1 - t) + _SKY_ZENITH * t).astype(np.uint8)
        is_sky = ~np.isfinite(row_depth)
        self._base_rgb = np.where(is_sky[:, None], sky, _HAZE)[:, None, :].repeat(w, axis=1)
        self._base_rgb = np.ascontiguousarray(self._base_rgb)
        self._base_seg = np.full((h, w), CLS_OTHER, dtype=np.uint8)
        self._base_depth = np.repeat(np.minimum(row_depth, SKY_DEPTH_M)[:, None], w, axis=1)
        self._base_depth = self._base_depth.astype(np.float32)
        k_inv = np.array([[1 / self._fx, 0, -self._cx / self._fx],
                          [0, 1 / self._fx, -self._cy / self._fx],
                          [0, 0, 1.0]])
        shift = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5 + self._ground_row0], [0, 0, 1.0]])
        ground_from_dir = np.array([[-c.camera_z_m, 0, c.camera_x_m],
                                    [0, -c.camera_z_m, 0],
                                    [0, 0, 1.0]])
        self._ego_ground_from_pixel = ground_from_dir @ self._R.T @ k_inv @ shift

    def _setup_bev(self) -> None:
        c = self.cfg
        f, lat, hb, wb = c.bev_forward_m, c.bev_lateral_m, c.bev_height_px, c.bev_width_px
        self._ego_from_bev_pixel = np.array([[0, -f / hb, f - 0.5 * f / hb],
                                             [-2 * lat / wb, 0, lat - lat / wb],
                                             [0, 0, 1.0]])

    def _setup_lidar(self) -> None:
        c = self.cfg
        az = wrap_angle(2 * np.pi * np.arange(c.lidar_azimuth_rays) / c.lidar_azimuth_rays)
        az = np.sort(az[np.cos(az) >= -1e-12])  # only rays into x >= 0 can land in the BEV grid
        self._ray_dir = np.stack([np.cos(az), np.sin(az)], axis=-1)
        elev = np.radians(np.linspace(c.lidar_min_elev_deg, c.lidar_max_elev_deg, c.lidar_channels))
        k = np.tan(elev)
        self._slope = np.where(np.abs(k) < 1e-9, 1e-9, k)
        self._sec = 1.0 / np.cos(elev)
        with np.errstate(divide="ignore"):
            self._ground_range = np.where(self._slope < 0, c.lidar_z_m / -self._slope, np.inf)
        # the ground's returns are the same every frame: histogrammed once, a frame only moves the
        # returns of the beams a box stops first
        rays, chans = np.meshgrid(np.arange(len(az)), np.arange(c.lidar_channels), indexing="ij")
        ground = np.broadcast_to(self._ground_range, rays.shape)
        self._ground_cell = self._lidar_cells(rays.ravel(), chans.ravel(), ground.ravel(), on_box=False)
        self._ground_counts = np.bincount(self._ground_cell[self._ground_cell >= 0], minlength=2 * c.bev_height_px * c.bev_width_px)

    def _lidar_cells(self, ray: np.ndarray, chan: np.ndarray, r: np.ndarray, on_box: bool) -> np.ndarray:
        """Flat BEV histogram cell (into (2, Hb, Wb)) of the return at range ``r`` of each beam (ray
        index, channel index), on a box or on the ground (height 0); -1 where it is beyond the
        maximum range or outside the grid."""
        c = self.cfg
        hb, wb = c.bev_height_px, c.bev_width_px
        cell = np.full(len(r), -1, dtype=np.int64)
        valid = np.flatnonzero(r * self._sec[chan] <= c.lidar_range_m)
        rv, ray, chan = r[valid], ray[valid], chan[valid]
        zv = c.lidar_z_m + self._slope[chan] * rv if on_box else np.zeros(len(rv))
        x = rv * self._ray_dir[ray, 0]
        y = rv * self._ray_dir[ray, 1]
        row = np.floor((c.bev_forward_m - x) * hb / c.bev_forward_m).astype(np.int64)
        col = np.floor((c.bev_lateral_m - y) * wb / (2 * c.bev_lateral_m)).astype(np.int64)
        inb = (row >= 0) & (row < hb) & (col >= 0) & (col < wb)
        height_bin = (zv[inb] >= c.lidar_split_z_m).astype(np.int64)
        cell[valid[inb]] = (height_bin * hb + row[inb]) * wb + col[inb]
        return cell

    # ----------------------------------------------------------------- per frame

    def _frame(self, ego_xy: Any, ego_heading: float, dynamic_boxes: Boxes | None, camera: bool,
               bev: bool) -> _Frame:
        """Pose matrices and the boxes the camera (``camera``) and BEV sensors (``bev``) may see."""
        ego_xy = np.asarray(ego_xy, dtype=np.float64).reshape(2)
        radius = max(self.cfg.camera_max_distance_m if camera else 0.0, self._bev_reach if bev else 0.0)
        s_idx, s_dist = self._grid.query(ego_xy, radius)
        dyn = dynamic_boxes if dynamic_boxes is not None else Boxes.empty()
        d_dist = np.hypot(*(dyn.xy - ego_xy).T) - np.hypot(dyn.length, dyn.width) / 2
        near = d_dist <= radius
        return _Frame(ego_xy, float(ego_heading), _affine_world_from_ego(ego_xy, ego_heading),
                      s_idx, s_dist, dyn.take(near), d_dist[near])

    def render(self, ego_xy: Any, ego_heading: float, dynamic_boxes: Boxes | None = None,
               labels: bool = True) -> dict[str, np.ndarray]:
        """All enabled sensors for an ego at world ``ego_xy`` with world heading ``ego_heading``.

        Returns ``rgb`` uint8 (H, W, 3), ``seg_front`` uint8 (H, W), ``depth_front`` float16 (H, W)
        (z-depth along the camera axis, sky 1000 m), ``lidar_bev`` float32 (2, Hb, Wb) and
        ``seg_bev`` uint8 (Hb, Wb); keys of disabled sensors are absent. ``labels=False`` leaves
        out the label images (``seg_front``, ``depth_front``, ``seg_bev``), which a driving policy
        does not read: ``rgb`` and ``lidar_bev`` are the same arrays either way.
        """
        c = self.cfg
        fr = self._frame(ego_xy, ego_heading, dynamic_boxes, c.render_camera,
                         c.render_lidar or (c.render_seg_bev and labels))
        out: dict[str, np.ndarray] = {}
        if c.render_camera:
            rgb, seg, depth = self._camera(fr, labels)
            out["rgb"] = rgb
            if labels:
                out["seg_front"], out["depth_front"] = seg, depth
        if c.render_lidar:
            out["lidar_bev"] = self._lidar(fr)
        if c.render_seg_bev and labels:
            out["seg_bev"] = self._seg_bev(fr)
        return out

    def render_camera(self, ego_xy: Any, ego_heading: float,
                      dynamic_boxes: Boxes | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Only the camera: (rgb, seg_front, depth_front) as in :meth:`render`, whatever the flags."""
        return self._camera(self._frame(ego_xy, ego_heading, dynamic_boxes, True, False))

    def render_lidar(self, ego_xy: Any, ego_heading: float,
                     dynamic_boxes: Boxes | None = None) -> np.ndarray:
        """Only the LiDAR BEV histogram, as ``render()["lidar_bev"]``, whatever the flags."""
        return self._lidar(self._frame(ego_xy, ego_heading, dynamic_boxes, False, True))

    def render_seg_bev(self, ego_xy: Any, ego_heading: float,
                       dynamic_boxes: Boxes | None = None) -> np.ndarray:
        """Only the top-down semantics, as ``render()["seg_bev"]``, whatever the flags."""
        return self._seg_bev(self._frame(ego_xy, ego_heading, dynamic_boxes, False, True))

    # ----------------------------------------------------------------- camera

    def _in_view(self, fr: _Frame, xy: np.ndarray, mid_z: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Whether each bounding sphere (world centre ``(xy, mid_z)``, ``radius``) may reach the
        image: False only if it lies wholly behind the near plane or wholly beyond the left or right
        side of the view widened by two pixels, where the rasteriser draws none of its faces (the
        projected polygons fall outside the image by more than the half-pixel fill rounding)."""
        c = self.cfg
        ego = np.concatenate([world_to_ego(xy, fr.ego_xy, fr.heading), mid_z[:, None]], axis=-1)
        cam = (ego - self._cam_pos) @ self._R.T
        k = (c.camera_width_px / 2 + 2) / self._fx  # tan of the widened half-angle
        reach = radius * math.hypot(1.0, k) + 1e-6
        return ((cam[:, 2] + radius + 1e-6 >= _NEAR_M) & (cam[:, 0] - k * cam[:, 2] <= reach)
                & (-cam[:, 0] - k * cam[:, 2] <= reach))

    def _camera_mesh(self, fr: _Frame) -> _Mesh:
        """Faces of the boxes within the camera's draw distance that may reach the image (the others
        would be dropped face by face further on; culling them per box first saves that work)."""
        lim = self.cfg.camera_max_distance_m
        sidx = fr.static_idx[fr.static_dist <= lim]
        sidx = sidx[self._in_view(fr, self.static.xy[sidx], self._static_mid_z[sidx], self._static_radius[sidx])]
        st = self._static_face_start
        static = self._static_mesh.take(_ranges(st[sidx], st[sidx + 1] - st[sidx]))
        near = fr.dynamic.take(fr.dynamic_dist <= lim)
        dyn = _build_mesh(near.take(self._in_view(fr, near.xy, near.z0 + near.height / 2, _bounding_radius(near))))
        return _Mesh(*(np.concatenate([getattr(static, f.name), getattr(dyn, f.name)])
                       for f in fields(_Mesh)))

    def _camera(self, fr: _Frame, labels: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Ground homography under sky and haze, then box faces back to front into a face-id buffer
        that colours, classes and (per-pixel, from each face's plane) depths are read from; without
        ``labels`` only the colours (semantics and depth None)."""
        c = self.cfg
        h, w = c.camera_height_px, c.camera_width_px
        rgb = self._base_rgb.copy()
        seg = self._base_seg.copy() if labels else None
        depth = self._base_depth.copy() if labels else None
        r0 = self._ground_row0
        if r0 < h:
            hm = self._raster_from_world @ fr.world_from_ego @ self._ego_ground_from_pixel
            inv = cv2.WARP_INVERSE_MAP
            rgb[r0:] = cv2.warpPerspective(self.ground.rgb, hm, (w, h - r0), flags=cv2.INTER_LINEAR | inv,
                                           borderMode=cv2.BORDER_CONSTANT, borderValue=self._border_rgb)
            if labels:
                seg[r0:] = cv2.warpPerspective(self.ground.classes, hm, (w, h - r0),
                                               flags=cv2.INTER_NEAREST | inv,
                                               borderMode=cv2.BORDER_CONSTANT, borderValue=CLS_NON_DRIVABLE)

        def result() -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
            return rgb, seg, depth.astype(np.float16) if labels else None

        m = self._camera_mesh(fr)
        cam_world = np.array([*(fr.world_from_ego @ [c.camera_x_m, 0.0, 1.0])[:2], c.camera_z_m])
        m = m.take(np.einsum("fk,fk->f", m.normal, cam_world - m.centre) > 1e-9)  # back faces
        if len(m.verts) == 0:
            return result()

        def to_camera(p: np.ndarray) -> np.ndarray:
            ego = np.concatenate([world_to_ego(p[..., :2], fr.ego_xy, fr.heading), p[..., 2:]], axis=-1)
            return (ego - self._cam_pos) @ self._R.T

        verts = to_camera(m.verts)
        z = verts[..., 2]
        inside = z >= _NEAR_M
        v0, v1, v2 = verts[:, 0], verts[:, 1], verts[:, 2]
        nrm = np.cross(v1 - v0, v2 - v0)
        dist = np.einsum("fk,fk->f", nrm, v0)
        ok = inside.any(axis=1) & (np.abs(dist) > 1e-9 * np.linalg.norm(nrm, axis=1))
        coef = nrm / np.where(ok, dist, 1.0)[:, None]  # 1/z = coef . (xn, yn, 1) on the face plane

        scale = np.array([self._fx, self._fx]) * (1 << _SHIFT)
        offset = (np.array([self._cx, self._cy]) - 0.5) * (1 << _SHIFT)
        lim = np.array([w, h]) << _SHIFT

        def on_screen(p: np.ndarray) -> np.ndarray:  # bounding box of pixel polygons meets the image
            return (p.max(axis=-2) >= 0).all(axis=-1) & (p.min(axis=-2) < lim).all(axis=-1)

        full = np.flatnonzero(ok & inside.all(axis=1))
        uv = np.rint(verts[full, :, :2] / z[full, :, None] * scale + offset).astype(np.int32)
        vis = on_screen(uv)
        full, uv = full[vis], uv[vis]
        polys: list[np.ndarray] = list(uv)
        keys = [to_camera(m.centre[full])[:, 2]]
        zmin, zmax = [z[full].min(axis=1)], [z[full].max(axis=1)]
        faces = [full]
        for f in np.flatnonzero(ok & ~inside.all(axis=1)):
            clipped = _clip_near(verts[f, : m.nvert[f]], _NEAR_M)
            if len(clipped) < 3:
                continue
            p = np.rint(clipped[:, :2] / clipped[:, 2:] * scale + offset).astype(np.int32)
            if not on_screen(p):
                continue
            polys.append(p)
            cz = clipped[:, 2]
            keys.append([cz.mean()])
            zmin.append([cz.min()])
            zmax.append([cz.max()])
            faces.append([f])
        if not polys:
            return result()
        face_of, zmin_of, zmax_of = np.concatenate(faces), np.concatenate(zmin), np.concatenate(zmax)

        ids = np.full((h, w), -1, dtype=np.int32)
        for i in np.argsort(-np.concatenate(keys), kind="stable"):
            cv2.fillConvexPoly(ids, polys[i], int(i), cv2.LINE_8, _SHIFT)

        flat = ids.ravel()
        pix = np.flatnonzero(flat >= 0)
        if len(pix):
            slot = flat[pix]
            face = face_of[slot]
            rgb.reshape(-1, 3)[pix] = m.color[face]
            if not labels:
                return result()
            seg.ravel()[pix] = m.cls[face]
            cf = coef[face]
            inv = cf[:, 0] * self._xn_img[pix] + cf[:, 1] * self._yn_img[pix] + cf[:, 2]
            with np.errstate(divide="ignore"):
                zpix = np.clip(1.0 / inv, zmin_of[slot], zmax_of[slot])
            depth.ravel()[pix] = np.minimum(zpix, SKY_DEPTH_M)
        return result()

    # ----------------------------------------------------------------- BEV

    def _bev_boxes(self, fr: _Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Ego-frame footprints ``(K, 4, 2)``, base, top and class of boxes touching the BEV area."""
        if fr.bev is None:
            d = fr.dynamic
            corners = np.concatenate([self._static_corners[fr.static_idx],
                                      box_corners(d.xy, d.yaw, d.length, d.width) if len(d)
                                      else np.zeros((0, 4, 2))])
            ego = world_to_ego(corners, fr.ego_xy, fr.heading)
            z0 = np.concatenate([self.static.z0[fr.static_idx], d.z0])
            top = z0 + np.concatenate([self.static.height[fr.static_idx], d.height])
            cls = np.concatenate([self.static.cls[fr.static_idx], d.cls])
            lo, hi = ego.min(axis=1), ego.max(axis=1)
            f, lat = self.cfg.bev_forward_m, self.cfg.bev_lateral_m
            keep = (hi[:, 0] >= 0) & (lo[:, 0] <= f) & (hi[:, 1] >= -lat) & (lo[:, 1] <= lat)
            fr.bev = (ego[keep], z0[keep], top[keep], cls[keep])
        return fr.bev

    def _seg_bev(self, fr: _Frame) -> np.ndarray:
        """Ground classes warped into the BEV grid, footprints of class 3 then class 2 on top."""
        c = self.cfg
        hb, wb = c.bev_height_px, c.bev_width_px
        mat = self._raster_from_world @ fr.world_from_ego @ self._ego_from_bev_pixel
        seg = cv2.warpAffine(self.ground.classes, mat[:2], (wb, hb),
                             flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=CLS_NON_DRIVABLE)
        ego, _, _, cls = self._bev_boxes(fr)
        if len(ego):
            px = np.stack([(c.bev_lateral_m - ego[..., 1]) * wb / (2 * c.bev_lateral_m) - 0.5,
                           (c.bev_forward_m - ego[..., 0]) * hb / c.bev_forward_m - 0.5], axis=-1)
            pts = np.rint(_inset_half_pixel(px) * (1 << _SHIFT)).astype(np.int32)
            for k in (CLS_OTHER, CLS_OBJECT):
                for i in np.flatnonzero(cls == k):
                    cv2.fillConvexPoly(seg, pts[i], k, cv2.LINE_8, _SHIFT)
        return seg

    def _lidar(self, fr: _Frame) -> np.ndarray:
        """Nearest hit per (azimuth, channel) against box volumes (2-D slabs on the footprint, then
        the height slab) or the ground, histogrammed into the two BEV height bins."""
        c = self.cfg
        hb, wb = c.bev_height_px, c.bev_width_px
        ego, z0, top, _ = self._bev_boxes(fr)
        rays = self._ray_dir
        box_range = np.full((len(rays), c.lidar_channels), np.inf)
        if len(ego):
            centre = ego.mean(axis=1)
            half_a = (ego[:, 0] + ego[:, 1]) / 2 - centre
            half_b = (ego[:, 1] + ego[:, 2]) / 2 - centre
            ha, hb_ = np.linalg.norm(half_a, axis=1), np.linalg.norm(half_b, axis=1)
            ax_a, ax_b = _unit(half_a), _unit(half_b)
            ca, cb = (centre * ax_a).sum(axis=1), (centre * ax_b).sum(axis=1)
            keep = (ha > 1e-6) & (hb_ > 1e-6) & ~((np.abs(ca) < ha) & (np.abs(cb) < hb_))
            ha, hb_, ax_a, ax_b, ca, cb, z0, top = (
                v[keep] for v in (ha, hb_, ax_a, ax_b, ca, cb, z0, top))
            if len(ha):
                t_en, t_ex = self._slab(rays @ ax_a.T, ca, ha)
                t_en2, t_ex2 = self._slab(rays @ ax_b.T, cb, hb_)
                t_en, t_ex = np.maximum(t_en, t_en2), np.minimum(t_ex, t_ex2)
                ri, ki = np.nonzero((t_en <= t_ex) & (t_ex > 0) & (t_en < c.lidar_range_m))
                if len(ri):
                    te = np.maximum(t_en[ri, ki], 0.0)[:, None]
                    tx = t_ex[ri, ki][:, None]
                    za = (z0[ki][:, None] - c.lidar_z_m) / self._slope
                    zb = (top[ki][:, None] - c.lidar_z_m) / self._slope
                    t_in = np.maximum(te, np.minimum(za, zb))
                    t_out = np.minimum(tx, np.maximum(za, zb))
                    rng = np.where(t_in <= t_out, t_in, np.inf)
                    starts = np.flatnonzero(np.r_[True, ri[1:] != ri[:-1]])
                    box_range[ri[starts]] = np.minimum.reduceat(rng, starts, axis=0)
        beam = np.flatnonzero(box_range < self._ground_range)  # beams a box stops before the ground
        counts = self._ground_counts.copy()
        if len(beam):
            n_cells = len(counts)
            ground = self._ground_cell[beam]
            counts -= np.bincount(ground[ground >= 0], minlength=n_cells)
            box = self._lidar_cells(beam // c.lidar_channels, beam % c.lidar_channels, box_range.ravel()[beam], on_box=True)
            counts += np.bincount(box[box >= 0], minlength=n_cells)
        clipped = np.minimum(counts, c.lidar_clip_count) / c.lidar_clip_count
        return clipped.astype(np.float32).reshape(2, hb, wb)

    @staticmethod
    def _slab(d: np.ndarray, centre: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Entry/exit ray parameters through the slab ``|s - centre| <= half`` along one box axis."""
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)
        t1 = (centre - half) / d
        t2 = (centre + half) / d
        return np.minimum(t1, t2), np.maximum(t1, t2)
