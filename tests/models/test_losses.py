"""P-CSG's penalties, label surgery and alignment against numbers worked out by hand from the
equations (models.md §1.4-1.5, paper Eq. (5)-(8))."""

from __future__ import annotations

import math

import pytest
import torch

from robustdrive.models import losses as L

HALF = 2.3  # ego half-length used in the examples, m


def plans(xs: list[list[float]]) -> torch.Tensor:
    """Waypoints (B, 4, 2) on the x axis."""
    x = torch.tensor(xs, dtype=torch.float64)
    return torch.stack([x, torch.zeros_like(x)], dim=-1)


def test_plan_speed_is_first_two_waypoints_over_half_a_second():
    wp = torch.tensor([[[1.0, 0.0], [4.0, 4.0], [9.0, 9.0], [20.0, 0.0]]])
    assert L.plan_speed(wp).item() == pytest.approx(5.0 / 0.5)


def test_red_light_penalty_matches_hand_computation():
    wp = plans([[1, 2.5, 4, 6]] * 4)
    light = torch.tensor([L.LIGHT_RED, L.LIGHT_GREEN, L.LIGHT_YELLOW, L.LIGHT_RED])
    line = torch.tensor([5.0, 5.0, -1.0, L.NO_STOP_LINE], dtype=torch.float64)
    per = L.red_light_penalty_per_sample(wp, light, line, HALF)
    # sample 0: d = x - 5 + 2.3 = [-1.7, -0.2, 1.3, 3.3] -> (0.2 * 1.3^2 + 0.1 * 3.3^2) / 4
    s0 = (0.2 * 1.3 ** 2 + 0.1 * 3.3 ** 2) / 4
    # sample 2: centre 1 m past the line: d = x + 1 + 2.3 - 1 = [3.3, 4.8, 6.3, 8.3], clipped at 5
    s2 = (0.4 * 3.3 ** 2 + 0.3 * 4.8 ** 2 + 0.2 * 25 + 0.1 * 25) / 4
    assert per.tolist() == pytest.approx([s0, 0.0, s2, 0.0])
    assert s0 == pytest.approx(0.35675) and s2 == pytest.approx(4.692)
    # averaged over the two samples a red/yellow light with a stop line applies to
    assert L.red_light_penalty(wp, light, line, HALF).item() == pytest.approx((s0 + s2) / 2)


def test_red_light_penalty_is_zero_without_red_samples_and_has_gradients():
    wp = plans([[1, 2.5, 4, 6]]).requires_grad_(True)
    assert L.red_light_penalty(wp, torch.tensor([L.LIGHT_GREEN]), torch.tensor([1.0]), HALF).item() == 0.0
    p = L.red_light_penalty(wp, torch.tensor([L.LIGHT_RED]), torch.tensor([5.0], dtype=torch.float64), HALF)
    p.backward()
    # d/dx_k of c_k d_k^2 / 4 = c_k d_k / 2 on the waypoints past the line
    assert wp.grad[0, :, 0].tolist() == pytest.approx([0.0, 0.0, 0.2 * 1.3 / 2, 0.1 * 3.3 / 2])


def test_speed_and_stop_sign_penalties_match_hand_computation():
    wp = torch.tensor([[[1.0, 0.0], [3.0, 0.0], [5.0, 0.0], [7.0, 0.0]],
                       [[0.5, 0.0], [1.5, 0.0], [2.5, 0.0], [3.5, 0.0]]])  # v = 4 and 2 m/s
    headings = torch.tensor([[0.0, 0.1, 0.2, 0.3, math.pi / 6], [0.0, 0.0, 0.0, 0.0, 1.0]])
    # sample 0: |sin(pi/6)| * (4 - 2.5) = 0.75; sample 1: v below 2.5 -> 0
    assert L.speed_penalty(wp, headings, eps_mps=2.5).item() == pytest.approx(0.75 / 2)
    stop = torch.tensor([1.0, 0.0])
    # only sample 0 is in a stop zone: 4 - 1.5 = 2.5, averaged over the whole batch of 2
    assert L.stop_sign_penalty(wp, stop, eps_mps=1.5).item() == pytest.approx(2.5 / 2)


def test_label_surgery_zeroes_expert_plans_that_run_the_red_light():
    gt = plans([[1, 2.5, 4, 6], [0.5, 1, 1.5, 2], [1, 2.5, 4, 6]])
    light = torch.tensor([L.LIGHT_RED, L.LIGHT_RED, L.LIGHT_GREEN])
    line = torch.tensor([5.0, 5.0, 5.0], dtype=torch.float64)
    target, violates = L.label_surgery(gt, light, line, HALF)
    assert violates.tolist() == [True, False, False]
    assert torch.equal(target[0], torch.zeros(4, 2, dtype=torch.float64))
    assert torch.equal(target[1:], gt[1:])


def test_gaussian_kls_match_closed_forms():
    mu, lv = torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, math.log(2.0)]])
    # -1/2 [(1 + 0 - 1 - 1) + (1 + log 2 - 0 - 2)]
    assert L.kl_standard_normal(mu, lv).item() == pytest.approx(-0.5 * (-1 + math.log(2) - 1))
    # N(0, 1) vs N(0, 4): (s1/s2 + s2/s1 - 2) / 4 = (0.25 + 4 - 2) / 4
    z = torch.zeros(1, 1)
    assert L.symmetric_kl(z, z, z, torch.full((1, 1), math.log(4.0))).item() == pytest.approx(0.5625)
    mu_m, var_m = L.merge_gaussians(torch.tensor(1.0), torch.tensor(4.0), torch.tensor(3.0), torch.tensor(8.0))
    assert (mu_m.item(), var_m.item()) == (2.0, 3.0)


def test_contrastive_alignment_matches_both_equations():
    # unit variances: sKL of two Gaussians is (mu_a - mu_b)^2 / 2
    mu_a, mu_b = torch.tensor([[0.0], [1.0]]), torch.tensor([[0.0], [0.0]])
    zero = torch.zeros(2, 1)
    # official: D_0 = mean(0, 0.5) = 0.25; roll by 1 pairs (a1, b0), (a0, b1): D_1 = 0.25 -> min(., 0.01)
    assert L.contrastive_alignment(mu_a, zero, mu_b, zero, 0.01, "official").item() == pytest.approx(0.25 - 0.01)
    # paper Eq. (5): d = [[0, 0], [0.5, 0.5]]; diagonal 0 + 0.5, off-diagonal max(0, 0.01 - d) = 0.01 + 0
    assert L.contrastive_alignment(mu_a, zero, mu_b, zero, 0.01, "paper").item() == pytest.approx((0.5 + 0.01) / 4)
    with pytest.raises(ValueError, match="official, paper"):
        L.contrastive_alignment(mu_a, zero, mu_b, zero, 0.01, "other")


def test_alignment_pulls_matched_pairs_and_stops_pushing_at_the_margin():
    mu = torch.randn(4, 8, requires_grad=True)
    far = torch.randn(4, 8) * 10
    lv = torch.zeros(4, 8)
    loss = L.contrastive_alignment(mu, lv, far, lv)
    loss.backward()
    # every negative pair is far beyond the margin: only the matched-pair pull remains
    pull = torch.autograd.grad(L.symmetric_kl(mu, lv, far, lv).mean(), mu)[0]
    assert torch.allclose(mu.grad, pull)


def test_weighted_bce_and_focal_loss():
    logits, target = torch.tensor([0.0, 0.0]), torch.tensor([1.0, 0.0])
    # both samples lose log 2; the weights cancel in the normalised mean
    assert L.weighted_bce(logits, target, 5.0).item() == pytest.approx(math.log(2))
    heat = torch.tensor([[1.0, 0.5]])
    p = torch.sigmoid(torch.tensor(0.0))
    expected = -(1 - p) ** 2 * math.log(p) - (1 - 0.5) ** 4 * p ** 2 * math.log(1 - p)
    assert L.gaussian_focal_loss(torch.zeros(1, 2), heat).item() == pytest.approx(expected.item())


def test_interfuser_light_label_is_red_only_near_the_stop_line():
    from robustdrive.models.interfuser import traffic_light_target
    from robustdrive.training.shards import NO_STOP_LINE

    light = torch.tensor([L.LIGHT_RED, L.LIGHT_RED, L.LIGHT_YELLOW, L.LIGHT_RED, L.LIGHT_GREEN, L.LIGHT_RED])
    stop_x = torch.tensor([8.0, 40.0, 14.9, -3.0, 5.0, NO_STOP_LINE])
    assert traffic_light_target(light, stop_x, 15.0).tolist() == [1, 0, 1, 0, 0, 0]
    assert traffic_light_target(light, stop_x, 50.0).tolist() == [1, 1, 1, 0, 0, 0]


W = (20 * 64 - 2) / 2  # empty-to-occupied cell ratio of the example below


@pytest.mark.parametrize("density_loss, expected", [("balanced_l1", 1.0), ("balanced_bce", W * 0.1 / (W * 0.1 + 0.9))])
def test_interfuser_occupancy_loss_minimiser(density_loss, expected):
    """A cell that holds an object in 2 of 20 frames (no other cell ever does): fitting one
    occupancy logit per cell, the original balanced L1 drives that cell's p to 1 (a step: an object
    seen in every frame), the balanced cross-entropy to the smooth wq / (wq + 1 - q) of the
    posterior q = 0.1, w = 1278 empty / 2 occupied cells."""
    from robustdrive.models import create_model

    model = create_model("interfuser", density_loss=density_loss)
    grid = model.config.grid
    b = 20
    boxes = torch.zeros(b, 1, 7)
    boxes[:, 0, 1:3] = torch.as_tensor(grid.centres()[3, 4], dtype=torch.float32)
    boxes[:, 0, 4:6] = torch.tensor([4.6, 2.0])
    batch = {"boxes": boxes, "boxes_mask": (torch.arange(b) < 2)[:, None], "waypoints": torch.zeros(b, 4, 2),
             "light_state": torch.zeros(b, dtype=torch.long), "stop_line_x": torch.zeros(b), "stop_sign": torch.zeros(b, dtype=torch.long)}
    logits = torch.zeros(grid.rows, grid.cols, requires_grad=True)
    opt = torch.optim.Adam([logits], lr=0.05)
    for _ in range(400):
        occupancy = torch.sigmoid(logits)[None, ..., None].expand(b, -1, -1, 1)
        density = torch.cat([occupancy, torch.zeros(b, grid.rows, grid.cols, 6)], dim=-1)
        out = {"waypoints": torch.zeros(b, 4, 2), "density": density, "light": torch.zeros(b, 2), "stop_sign": torch.zeros(b, 2)}
        opt.zero_grad()
        model.loss(out, batch)["traffic"].backward()
        opt.step()
    p = torch.sigmoid(logits).detach()
    assert float(p.flatten()[torch.arange(p.numel()) != 3 * grid.cols + 4].max()) < 0.05
    assert float(p[3, 4]) == pytest.approx(expected, abs=0.02)


def test_interfuser_rejects_an_unknown_density_loss():
    from robustdrive.models import create_model

    with pytest.raises(ValueError, match="valid: balanced_bce, balanced_l1"):
        create_model("interfuser", density_loss="focal")
