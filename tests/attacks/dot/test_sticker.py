"""The sticker maths (robustdrive.attacks.dot.sticker): hand-computed pixels, the blend, bounds, gradients."""

from __future__ import annotations

import math

import pytest
import torch

from robustdrive.attacks import create_attack
from robustdrive.attacks.dot import DotParametrisation, Sticker, dot_bounds

from ._stickers import C, H, W, one_dot


def test_single_dot_hand_computed_pixels():
    # one dot centred on pixel (32, 80), r = 2 px, alpha 0.3, beta 2, over a flat 0.2 image
    atk = create_attack("dot", n_dots=1, sticker=one_dot(C, (1.0, 0.0, 0.5), 0.3, 2.0))
    x = torch.full((1, 3, H, W), 0.2)
    y = atk.perturb(None, {"rgb": x})[0]
    # centre: m = 0.3 exp(-((1e-6 / 4) ** 2)) = 0.3 (to 1e-13): (1 - m) 0.2 + m g
    assert y[:, 32, 80].tolist() == pytest.approx([0.44, 0.14, 0.29], abs=1e-6)
    # one pixel right: d^2 = 1, rho^2 = 0.25, m = 0.3 exp(-0.0625) = 0.281824...
    m = 0.3 * math.exp(-(((1 + 1e-6) / 4) ** 2))
    assert m == pytest.approx(0.2818239, abs=1e-6)
    assert y[:, 32, 81].tolist() == pytest.approx([(1 - m) * 0.2 + m, (1 - m) * 0.2, (1 - m) * 0.2 + 0.5 * m], abs=1e-6)
    # two rows up: d^2 = 4, rho^2 = 1, m = 0.3 / e
    m = 0.3 * math.exp(-(((4 + 1e-6) / 4) ** 2))
    assert y[0, 30, 80].item() == pytest.approx((1 - m) * 0.2 + m, abs=1e-6)
    # diagonal (29, 77): d^2 = 9 + 9 = 18 -> rho^2 = 4.5, m = 0.3 exp(-20.25) ~ 4.8e-10
    m = 0.3 * math.exp(-(((18 + 1e-6) / 4) ** 2))
    assert y[0, 29, 77].item() == pytest.approx((1 - m) * 0.2 + m, abs=1e-7)
    # far away the image is untouched (m underflows to 0)
    assert torch.equal(y[:, :10], x[0, :, :10])


def test_beta_is_the_exponent_of_the_normalised_squared_distance():
    atk = create_attack("dot", n_dots=1, optimize_beta=True, sticker=one_dot(C, (1.0, 1.0, 1.0), 0.3, 2.0, beta=0.5))
    y = atk.apply(torch.zeros(1, 3, H, W))
    m = 0.3 * math.exp(-(((4 + 1e-6) / 4) ** 0.5))  # two columns right of the centre
    assert y[0, 0, 32, 82].item() == pytest.approx(m, abs=1e-6)


def test_dots_blend_in_sequence():
    # two dots on the same pixel: x1 = (1 - m1) x + m1 g1, x2 = (1 - m2) x1 + m2 g2 (order matters)
    s = {"image_size": [H, W], "center": [list(C), list(C)], "color": [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
         "alpha": [0.3, 0.2], "radius_px": [2.0, 3.0], "beta": [2.0, 2.0]}
    y = create_attack("dot", n_dots=2, sticker=s).apply(torch.full((1, 3, H, W), 0.5))[0, :, 32, 80]
    x1 = [0.7 * 0.5 + 0.3 * g for g in (1.0, 0.0, 0.0)]
    x2 = [0.8 * v + 0.2 * g for v, g in zip(x1, (0.0, 0.0, 1.0))]
    assert y.tolist() == pytest.approx(x2, abs=1e-6)


def test_zero_opacity_is_exactly_clean():
    k = 9
    s = Sticker.initial(k, dot_bounds("pcsg", H), (H, W)).to_dict()
    s["alpha"] = [0.0] * k
    x = torch.rand(3, 3, H, W, generator=torch.Generator().manual_seed(1))
    assert torch.equal(create_attack("dot", sticker=s).perturb(None, {"rgb": x}), x)


@pytest.mark.parametrize("preset,beta", [("pcsg", False), ("pcsg", True), ("li2019", False)])
def test_output_stays_in_unit_interval(preset, beta):
    rnd = create_attack("random_dots", preset=preset, optimize_beta=beta)
    g = torch.Generator().manual_seed(0)
    for seed in range(5):
        for x in (torch.zeros(1, 3, H, W), torch.ones(1, 3, H, W), torch.rand(2, 3, H, W, generator=g)):
            y = rnd.perturb(None, {"rgb": x}, states=[rnd.new_state(seed) for _ in range(len(x))])
            assert y.shape == x.shape and float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    y = create_attack("dot", preset=preset, optimize_beta=beta).apply(torch.ones(1, 3, H, W))
    assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0


def test_gradient_reaches_every_parameter():
    sticker = Sticker.initial(9, dot_bounds("pcsg", H, optimize_beta=True), (H, W))
    param = DotParametrisation(sticker, dot_bounds("pcsg", H, optimize_beta=True))
    assert param.free() == ["center", "color", "alpha", "radius_px", "beta"]
    g = torch.Generator().manual_seed(0)
    x, target = torch.rand(2, 3, H, W, generator=g), torch.rand(2, 3, H, W, generator=g)
    from robustdrive.attacks.dot import blend

    ((blend(x, **param()) - target) ** 2).sum().backward()
    for name, u in param.named_parameters():
        assert u.grad is not None and torch.isfinite(u.grad).all(), name
        assert (u.grad.abs() > 0).all(), f"{name}: no gradient on some dot"
    # li2019 fixes alpha and r: only centres and colours are fitted
    assert DotParametrisation(sticker, dot_bounds("li2019", H)).free() == ["center", "color"]


def test_initial_grid_and_bounds():
    b = dot_bounds("pcsg", H)
    assert b.alpha == (0.0, 0.3) and b.radius_px == (2.0, 10.0) and b.beta == (2.0, 2.0)
    assert dot_bounds("pcsg", 160).radius_px == (2.0, 25.0)
    assert dot_bounds("li2019", H).alpha == (0.9, 0.9) and dot_bounds("li2019", H).radius_px == (10.0, 10.0)
    s = Sticker.initial(9, b, (H, W))
    assert sorted({tuple(c) for c in s.center.tolist()}) == [(r, c) for r in (0.25, 0.5, 0.75) for c in (0.25, 0.5, 0.75)]
    assert torch.equal(s.color, torch.full((9, 3), 0.5))
    s.check(b)
