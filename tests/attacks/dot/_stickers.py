"""Shared by the Dot tests: the default camera size and one dot given by hand."""

from __future__ import annotations

H, W = 64, 160  # the default camera
C = (32 / 63, 80 / 159)  # normalised centre of pixel (32, 80): c * (H - 1, W - 1)


def one_dot(center, color, alpha, radius, beta=2.0, size=(H, W)) -> dict:
    return {"image_size": list(size), "center": [list(center)], "color": [list(color)], "alpha": [alpha],
            "radius_px": [radius], "beta": [beta]}
