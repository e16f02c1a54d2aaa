"""The dot and random_dots attacks and their configs (robustdrive.attacks.dot.attack)."""

from __future__ import annotations

import json

import pytest
import torch

from robustdrive.attacks import create_attack, list_attacks
from robustdrive.attacks.dot import DOTS_DIR, Dot, DotConfig, RandomDots, dot_bounds

from ._stickers import C, H, W, one_dot


def test_registered():
    assert {"dot", "random_dots"} <= set(list_attacks())
    assert create_attack("dot").tag == "dot,preset=pcsg"  # the preset, not the model: shell-safe, no glob brackets
    assert create_attack("dot", optimize_beta=True).tag == "dot,preset=pcsg,beta"
    assert create_attack("random_dots", preset="li2019").tag == "random_dots,preset=li2019"


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="preset"):
        create_attack("dot", preset="huge")
    with pytest.raises(ValueError, match="n_dots"):
        create_attack("dot", n_dots=0)
    with pytest.raises(ValueError, match="alpha must lie in"):
        create_attack("dot", n_dots=1, sticker=one_dot(C, (1, 1, 1), 0.5, 2.0))  # alpha_max is 0.3
    with pytest.raises(ValueError, match="radius_px must lie in"):
        create_attack("dot", n_dots=1, sticker=one_dot(C, (1, 1, 1), 0.3, 11.0))  # r_max is 25 * 64 / 160 = 10 px
    with pytest.raises(ValueError, match="radius_px must lie in"):
        create_attack("dot", n_dots=1, sticker=one_dot(C, (1, 1, 1), 0.3, 1.0))  # r_min is 2 px
    with pytest.raises(ValueError, match="1 dots, but n_dots=9"):
        create_attack("dot", sticker=one_dot(C, (1, 1, 1), 0.3, 2.0))
    with pytest.raises(ValueError, match="made for 64x160"):
        create_attack("dot", n_dots=1, sticker=one_dot(C, (1, 1, 1), 0.3, 2.0)).apply(torch.zeros(1, 3, 128, 320))


def test_random_dots_respect_bounds_and_are_reproducible_per_seed():
    for preset, beta in (("pcsg", False), ("pcsg", True), ("li2019", False)):
        rnd = create_attack("random_dots", preset=preset, optimize_beta=beta)
        b = dot_bounds(preset, H, beta)
        for seed in range(20):
            s = rnd.sample(H, W, rnd.new_state(seed))
            s.check(b)
        if preset == "li2019":
            assert torch.all(s.alpha == 0.9) and torch.all(s.radius_px == 10.0)
    rnd = RandomDots(RandomDots.Config())
    x = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(0))
    episode = rnd.new_state(7)
    a1 = rnd.perturb(None, {"rgb": x}, states=[episode])
    s1 = rnd.sample(H, W, episode).to_dict()
    assert torch.equal(rnd.perturb(None, {"rgb": x}, states=[episode]), a1)  # the same sticker for the whole episode
    assert rnd.sample(H, W, rnd.new_state(8)).to_dict() != s1
    assert rnd.sample(H, W, rnd.new_state(7)).to_dict() == s1
    other = create_attack(**rnd.to_spec())
    assert torch.equal(other.perturb(None, {"rgb": x}, states=[other.new_state(7)]), a1)


def test_the_config_is_pure_and_the_attack_reads_its_sticker_file(tmp_path):
    """DotConfig reads no file (a path is data); Dot reads it, and a wrong or contradicting one is one clear error."""
    missing = tmp_path / "none.json"
    assert DotConfig(path=str(missing)).sticker is None  # no file read while building the config
    with pytest.raises(ValueError, match=f"dot sticker {missing} does not exist"):
        Dot(DotConfig(path=str(missing)))
    shipped = DOTS_DIR / "latefusion.json"
    dot = Dot(DotConfig(path=str(shipped)))
    assert dot.config.sticker == json.loads(shipped.read_text())["sticker"] and dot.record["attack"] == "dot"
    with pytest.raises(ValueError, match="dot n_dots=4 contradicts the sticker"):
        Dot(DotConfig(n_dots=4, path=str(shipped)))


def test_a_sticker_fitted_as_the_authors_fit_theirs_is_its_own_threat_model():
    """The fit recipe is read from the sticker file, names the label (so reports keep the two fits
    apart) and the spec; robustdrive's default fit stays out of the spec, so the identity of runs made
    before the recipe was recorded holds; a recipe contradicting the file is one clear error."""
    authors, shipped = DOTS_DIR / "pcsg-authors.json", DOTS_DIR / "pcsg.json"
    dot = create_attack("dot", path=str(authors))
    assert dot.config.fit == "authors" and dot.tag == "dot,preset=pcsg,fit=authors" and "fit='authors'" in repr(dot)
    again = create_attack(**json.loads(json.dumps(dot.to_spec())))
    assert again.tag == dot.tag and again.config.sticker == dot.config.sticker
    plain = create_attack("dot", path=str(shipped))
    assert plain.tag == "dot,preset=pcsg" and "fit" not in plain.to_spec()["params"] and "fit=" not in repr(plain)
    assert create_attack("dot", path=str(shipped), fit="robustdrive").to_spec() == plain.to_spec()
    with pytest.raises(ValueError, match="dot fit='authors' contradicts the sticker .*pcsg.json \\(fit='robustdrive'\\)"):
        create_attack("dot", path=str(shipped), fit="authors")
    with pytest.raises(ValueError, match="unknown dot fit recipe 'mine'; valid recipes: robustdrive, authors"):
        create_attack("dot", fit="mine")
    assert json.loads(authors.read_text())["tag"] == dot.tag
