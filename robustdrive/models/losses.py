"""Training terms as pure tensor functions: P-CSG's penalties and label surgery, Gaussian KLs, the
contrastive symmetric-KL alignment, and the dense losses of the baselines.

Conventions (DESIGN §2): waypoints ``(B, T, 2)`` in the ego frame (x forward, y left, metres) at
0.5 s spacing; the desired speed of a plan is ``v = ||w1 - w0|| / 0.5`` (paper Eq. (8)), from the
first two waypoints. Light states follow ``info["privileged"]["light_state"]``: 0 none, 1 red,
2 yellow, 3 green. Formulas follow ``reference/models.md`` §1.4-1.5 (the official P-CSG code).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

LIGHT_NONE, LIGHT_RED, LIGHT_YELLOW, LIGHT_GREEN = 0, 1, 2, 3
NO_STOP_LINE = 1000.0  # stop_line_x of a sample without a governing light, m
RED_LIGHT_WEIGHTS = (0.4, 0.3, 0.2, 0.1)  # c_k of the red-light penalty (penalty_w [4, 3, 2, 1] / 10)


def plan_speed(waypoints: Tensor, dt: float = 0.5) -> Tensor:
    """Desired speed (B,) in m/s of each plan: ``||w1 - w0|| / dt``."""
    return torch.linalg.vector_norm(waypoints[:, 1] - waypoints[:, 0], dim=-1) / dt


def red_light_applies(light_state: Tensor, stop_line_x: Tensor) -> Tensor:
    """(B,) bool: a red or yellow light governs the ego's lane and has a stop line."""
    red = (light_state == LIGHT_RED) | (light_state == LIGHT_YELLOW)
    return red & (stop_line_x < NO_STOP_LINE) & torch.isfinite(stop_line_x)


def red_light_penalty_per_sample(waypoints: Tensor, light_state: Tensor, stop_line_x: Tensor, half_length_m: float,
                                 weights: tuple[float, ...] = RED_LIGHT_WEIGHTS, clip_m: float = 5.0) -> Tensor:
    """(B,) red-light penalty of each plan; 0 where no red/yellow light applies.

    ``d_k = x_k - x_line + L/2 - max(0, -x_line)`` is how far the front bumper at waypoint k is past
    the stop line, less the overshoot the ego centre already has; the penalty is
    ``sum_k c_k * clip(d_k, 0, clip_m)**2 / 4``.
    """
    applies = red_light_applies(light_state, stop_line_x)
    line = torch.where(applies, stop_line_x, torch.zeros_like(stop_line_x)).to(waypoints.dtype)
    c = torch.as_tensor(weights, dtype=waypoints.dtype, device=waypoints.device)
    overshoot = (-line).clamp_min(0)
    d = waypoints[..., 0] - line[:, None] + half_length_m - overshoot[:, None]
    per = (c * d.clamp(0, clip_m) ** 2 / 4).sum(dim=1)
    return torch.where(applies, per, torch.zeros_like(per))


def red_light_penalty(waypoints: Tensor, light_state: Tensor, stop_line_x: Tensor, half_length_m: float,
                      weights: tuple[float, ...] = RED_LIGHT_WEIGHTS, clip_m: float = 5.0) -> Tensor:
    """P_red: the per-sample penalty averaged over the samples a red/yellow light applies to (0 if none)."""
    applies = red_light_applies(light_state, stop_line_x)
    per = red_light_penalty_per_sample(waypoints, light_state, stop_line_x, half_length_m, weights, clip_m)
    return per.sum() / applies.sum().clamp_min(1)


def speed_penalty(waypoints: Tensor, headings: Tensor, eps_mps: float = 2.5, dt: float = 0.5) -> Tensor:
    """P_speed = mean_b |sin(theta_last - theta_0)| * max(v - eps, 0), theta the expert's headings (B, 5)."""
    turn = torch.sin(headings[:, -1] - headings[:, 0]).abs()
    return (turn * (plan_speed(waypoints, dt) - eps_mps).clamp_min(0)).mean()


def stop_sign_penalty(waypoints: Tensor, stop_sign: Tensor, eps_mps: float = 1.5, dt: float = 0.5) -> Tensor:
    """P_stop = mean over the whole batch of ``stop_sign * max(v - eps, 0)``."""
    return (stop_sign.to(waypoints.dtype) * (plan_speed(waypoints, dt) - eps_mps).clamp_min(0)).mean()


def label_surgery(gt_waypoints: Tensor, light_state: Tensor, stop_line_x: Tensor, half_length_m: float,
                  weights: tuple[float, ...] = RED_LIGHT_WEIGHTS, clip_m: float = 5.0) -> tuple[Tensor, Tensor]:
    """Replace expert plans that run a red light by standing still (all-zero waypoints).

    Returns the imitation targets and the (B,) mask of samples whose ground truth was replaced.
    """
    violates = red_light_penalty_per_sample(gt_waypoints, light_state, stop_line_x, half_length_m, weights, clip_m) > 0
    targets = torch.where(violates[:, None, None], torch.zeros_like(gt_waypoints), gt_waypoints)
    return targets, violates


def waypoint_l1(pred: Tensor, target: Tensor) -> Tensor:
    """L1 over the T x 2 values, averaged per sample and over the batch."""
    return (pred - target).abs().mean()


def kl_diag(mu1: Tensor, logvar1: Tensor, mu2: Tensor, logvar2: Tensor) -> Tensor:
    """Element-wise KL(N(mu1, e^lv1) || N(mu2, e^lv2)) of diagonal Gaussians (no reduction)."""
    return 0.5 * (logvar2 - logvar1 + (logvar1.exp() + (mu1 - mu2) ** 2) / logvar2.exp() - 1.0)


def symmetric_kl(mu1: Tensor, logvar1: Tensor, mu2: Tensor, logvar2: Tensor) -> Tensor:
    """Element-wise ``(KL(p||q) + KL(q||p)) / 2`` (paper Eq. (6))."""
    return 0.5 * (kl_diag(mu1, logvar1, mu2, logvar2) + kl_diag(mu2, logvar2, mu1, logvar1))


def kl_standard_normal(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(N(mu, e^lv) || N(0, I)) summed over the latent dimensions, averaged over the batch."""
    return (-0.5 * (1 + logvar - mu ** 2 - logvar.exp()).sum(dim=1)).mean()


def contrastive_alignment(mu_a: Tensor, logvar_a: Tensor, mu_b: Tensor, logvar_b: Tensor, margin: float = 0.01,
                          form: str = "official") -> Tensor:
    """Contrastive symmetric-KL alignment of two batches of diagonal Gaussians (LiDAR ``a``, camera ``b``).

    ``form="official"`` (default; the P-CSG code): with ``D_s`` the symmetric KL between ``a``
    rolled by ``s`` and ``b``, averaged over batch and latent dimensions,
    ``L = D_0 - (1 / (B - 1)) * sum_{s=1..B-1} min(D_s, margin)``: matched pairs are pulled
    together, mismatched ones pushed apart until they are ``margin`` apart.

    ``form="paper"`` (Eq. (5)): with ``d_ij`` the symmetric KL of pair (i, j) averaged over the
    latent dimensions, ``L = mean_ij(E * d + (1 - E) * max(0, margin - d))``, E the identity.
    """
    b = mu_a.shape[0]
    if form == "official":
        d0 = symmetric_kl(mu_a, logvar_a, mu_b, logvar_b).mean()
        if b < 2:
            return d0
        neg = [symmetric_kl(mu_a.roll(s, 0), logvar_a.roll(s, 0), mu_b, logvar_b).mean().clamp_max(margin) for s in range(1, b)]
        return d0 - torch.stack(neg).mean()
    if form == "paper":
        d = symmetric_kl(mu_a[:, None], logvar_a[:, None], mu_b[None], logvar_b[None]).mean(dim=-1)
        eye = torch.eye(b, dtype=d.dtype, device=d.device)
        return (eye * d + (1 - eye) * (margin - d).clamp_min(0)).mean()
    raise ValueError(f"unknown alignment form {form!r}; valid: official, paper")


def merge_gaussians(mu1: Tensor, var1: Tensor, mu2: Tensor, var2: Tensor) -> tuple[Tensor, Tensor]:
    """P-CSG's shared Gaussian: mean of the means, ``var1 / 4 + var2 / 4`` (the law of their average)."""
    return 0.5 * (mu1 + mu2), 0.25 * var1 + 0.25 * var2


def weighted_bce(logits: Tensor, target: Tensor, pos_weight: float, neg_weight: float = 1.0) -> Tensor:
    """Binary cross entropy with class weights, normalised like ``F.cross_entropy``'s weights:
    ``sum_i w_i l_i / sum_i w_i``."""
    t = target.to(logits.dtype)
    w = t * pos_weight + (1 - t) * neg_weight
    return (w * F.binary_cross_entropy_with_logits(logits, t, reduction="none")).sum() / w.sum().clamp_min(1e-12)


def gaussian_focal_loss(logits: Tensor, heat: Tensor, alpha: float = 2.0, gamma: float = 4.0) -> Tensor:
    """CenterNet's focal loss on a heatmap: positives where ``heat == 1``, negatives down-weighted by
    ``(1 - heat)**gamma``; normalised by the number of positives (at least 1)."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = heat.eq(1).to(logits.dtype)
    pos_loss = -(1 - p) ** alpha * torch.log(p) * pos
    neg_loss = -((1 - heat) ** gamma) * p ** alpha * torch.log(1 - p) * (1 - pos)
    return (pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp_min(1)


def resize_labels(labels: Tensor, size: tuple[int, int]) -> Tensor:
    """Class maps (B, H, W) subsampled (nearest) to ``size``, as long."""
    if tuple(labels.shape[-2:]) == tuple(size):
        return labels.long()
    return F.interpolate(labels[:, None].float(), size=size, mode="nearest")[:, 0].long()


def resize_dense(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Dense maps (B, H, W) resized (nearest, so sky depth stays sky) to ``size``."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x[:, None], size=size, mode="nearest")[:, 0]


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` over the entries where ``mask`` (broadcast to ``values``) is true; 0 if none."""
    m = mask.to(values.dtype).expand_as(values)
    return (values * m).sum() / m.sum().clamp_min(1)


def masked_l1(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean absolute error over the entries where ``mask`` (broadcast to ``pred``) is true; 0 if none."""
    return masked_mean((pred - target).abs(), mask)
