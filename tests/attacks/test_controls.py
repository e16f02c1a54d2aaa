"""Random-sign noise and the natural corruptions on a real camera frame."""

from __future__ import annotations

import pytest
import torch

from robustdrive.attacks import create_attack

from ._frames import real_frame


def test_noise_moves_every_pixel_by_eps_or_hits_the_bounds():
    policy, feats, priv = real_frame()
    atk = create_attack("noise", eps=0.02)
    x = feats["rgb"]
    d = (atk.perturb(policy, feats, priv) - x).abs()
    interior = (x > 0.02) & (x < 0.98)
    assert torch.allclose(d[interior], torch.full_like(d[interior], 0.02), atol=1e-6)
    assert float(d.max()) <= 0.02 + 1e-6


def test_noise_is_reproducible_per_episode_seed():
    policy, feats, priv = real_frame()
    atk = create_attack("noise")
    a = atk.perturb(policy, feats, priv, [atk.new_state(5)])
    assert torch.equal(a, atk.perturb(policy, feats, priv, [atk.new_state(5)]))
    assert not torch.equal(a, atk.perturb(policy, feats, priv, [atk.new_state(6)]))


def test_a_batch_row_draws_what_its_episode_draws_alone():
    """Lockstep: row i of a batch attacked with state i equals the frame attacked alone with that state."""
    policy, feats, priv = real_frame()
    atk = create_attack("noise")
    batch = {k: torch.cat([v, v, v]) for k, v in feats.items()}
    rows = atk.perturb(policy, batch, None, [atk.new_state(s) for s in (1, 2, 3)])
    alone = atk.perturb(policy, feats, priv, [atk.new_state(2)])
    assert torch.equal(rows[1:2], alone) and not torch.equal(rows[0:1], alone)


@pytest.mark.parametrize("name", ["gaussian_noise", "blur", "brightness", "contrast", "fog"])
def test_corruptions_get_stronger_with_severity_and_stay_in_range(name):
    policy, feats, priv = real_frame()
    dist = []
    for s in (1, 5):
        atk = create_attack(name, severity=s)
        y = atk.perturb(policy, feats, priv)
        assert y.shape == feats["rgb"].shape and y.min() >= 0 and y.max() <= 1
        dist.append(float((y - feats["rgb"]).abs().mean()))
    assert 0 < dist[0] < dist[1]


def test_fog_hides_far_pixels_more_than_near_ones():
    from robustdrive.attacks.corruptions import FOG_AIRLIGHT

    policy, feats, priv = real_frame()
    x = feats["rgb"][0]
    y = create_attack("fog", severity=4).perturb(policy, feats, priv)[0]
    depth = torch.as_tensor(priv["depth_front"])
    dx, dy = (x - FOG_AIRLIGHT).abs().sum(dim=0), (y - FOG_AIRLIGHT).abs().sum(dim=0)
    contrast_left = dy / dx.clamp_min(1e-6)  # the transmission exp(-3 d / V) where Koschmieder's law holds
    visible = dx > 0.15
    near, far = visible & (depth < 10), visible & (depth > 60)
    assert near.any() and far.any()
    assert float(contrast_left[far].mean()) < 0.5 * float(contrast_left[near].mean())


def test_bad_severity_names_the_valid_levels():
    with pytest.raises(ValueError, match=r"\(1, 2, 3, 4, 5\)"):
        create_attack("fog", severity=7)
