"""The scene primitive every part of the world is drawn and sensed as: :class:`Boxes`, oriented
extruded boxes (and octagonal plates) with a colour and a semantic class, as a structure of arrays.
Actors, traffic and the world build them; the sensors (:mod:`robustdrive.sim.sensors`) render them."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

CLS_DRIVABLE = 0  # semantic class: drivable area
CLS_NON_DRIVABLE = 1  # semantic class: non-drivable ground (sidewalk, kerb, verge)
CLS_OBJECT = 2  # semantic class: vehicles and pedestrians on the drivable area
CLS_OTHER = 3  # semantic class: everything else (buildings, poles, signs, sky)

SHAPE_BOX = 0  # Boxes.shape: an oriented, vertically extruded box
SHAPE_OCTAGON = 1  # Boxes.shape: an octagonal plate facing its yaw direction (stop sign)


@dataclass(eq=False)
class Boxes:
    """N boxes as a structure of arrays, world frame (x right, y down, z up; yaw as headings).

    A box stands on its base height ``z0`` and is ``height`` tall; its footprint is ``length``
    along the yaw direction by ``width`` across. Octagon boxes (``shape == 1``) are drawn by the
    camera as a plate of diameter ``height`` facing along the yaw (red face front, grey back);
    LiDAR and top-down views use their footprint. Emissive boxes are not shaded (lamp heads).
    """

    xy: np.ndarray  # (N, 2) float64 centre, m
    yaw: np.ndarray  # (N,) float64 heading, rad
    length: np.ndarray  # (N,) float64 extent along yaw, m
    width: np.ndarray  # (N,) float64 extent across yaw, m
    z0: np.ndarray  # (N,) float64 base height over the ground, m
    height: np.ndarray  # (N,) float64 vertical extent, m
    color: np.ndarray  # (N, 3) uint8 RGB
    cls: np.ndarray  # (N,) uint8 semantic class 0..3
    shape: np.ndarray  # (N,) uint8: 0 box, 1 octagon plate
    emissive: np.ndarray  # (N,) bool: drawn without shading

    def __post_init__(self) -> None:
        self.xy = np.asarray(self.xy, dtype=np.float64).reshape(-1, 2)
        n = len(self.xy)
        for name in ("yaw", "length", "width", "z0", "height"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64).reshape(n))
        self.color = np.asarray(self.color, dtype=np.uint8).reshape(n, 3)
        self.cls = np.asarray(self.cls, dtype=np.uint8).reshape(n)
        self.shape = np.asarray(self.shape, dtype=np.uint8).reshape(n)
        self.emissive = np.asarray(self.emissive, dtype=bool).reshape(n)

    def __len__(self) -> int:
        return len(self.xy)

    @staticmethod
    def empty() -> Boxes:
        """No boxes."""
        return Boxes(np.zeros((0, 2)), [], [], [], [], [], np.zeros((0, 3)), [], [], [])

    @staticmethod
    def build(xy: Any, yaw: Any, length: Any, width: Any, height: Any, *, z0: Any = 0.0,
              color: Any = (128, 128, 128), cls: Any = CLS_OTHER, shape: Any = SHAPE_BOX,
              emissive: Any = False) -> Boxes:
        """Boxes from per-box or shared values (broadcast over N = number of centres)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        n = len(xy)

        def per(v: Any, tail: tuple[int, ...] = ()) -> np.ndarray:
            return np.broadcast_to(np.asarray(v), (n, *tail)).copy()

        return Boxes(xy, per(yaw), per(length), per(width), per(z0), per(height), per(color, (3,)),
                     per(cls), per(shape), per(emissive))

    @staticmethod
    def concat(*boxes: Boxes) -> Boxes:
        """All boxes of the arguments, in order."""
        if not boxes:
            return Boxes.empty()
        return Boxes(**{f.name: np.concatenate([getattr(b, f.name) for b in boxes])
                        for f in fields(Boxes)})

    def take(self, idx: Any) -> Boxes:
        """The boxes selected by an index array or boolean mask."""
        return Boxes(**{f.name: getattr(self, f.name)[idx] for f in fields(Boxes)})
