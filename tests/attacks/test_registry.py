"""The attack registry: names, parameters, clear errors, readable reprs, rebuild from a spec."""

from __future__ import annotations

import pytest

from robustdrive.attacks import attack_params, create_attack, list_attacks


def test_every_attack_of_the_issue_is_registered():
    names = set(list_attacks())
    assert {"fgsm", "pgd", "rfgsm", "noise", "gaussian_noise", "blur", "brightness", "contrast", "fog"} <= names


def test_unknown_attack_names_the_valid_ones():
    with pytest.raises(ValueError, match="valid attacks: .*fgsm.*pgd"):
        create_attack("deepfool")


def test_unknown_parameter_names_the_valid_ones():
    with pytest.raises(ValueError, match="valid: eps, loss, target"):
        create_attack("fgsm", steps=3)


@pytest.mark.parametrize("eps", [-0.01, 1.5, "0.1"])
def test_eps_out_of_range_is_refused(eps):
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        create_attack("fgsm", eps=eps)


def test_unknown_loss_names_the_valid_ones():
    with pytest.raises(ValueError, match="expert_l1, deviation, directional, authors_ref"):
        create_attack("pgd", loss="cross_entropy")


def test_repr_tag_and_spec_round_trip():
    atk = create_attack("pgd", eps=0.02, steps=7)
    assert repr(atk) == "PGD(eps=0.02, steps=7, alpha=None, random_start=True, restarts=1, loss='expert_l1', target='left')"
    assert atk.tag == "pgd7@0.02"
    again = create_attack(**atk.to_spec())
    assert repr(again) == repr(atk)
    assert attack_params("pgd") == ["eps", "steps", "alpha", "random_start", "restarts", "loss", "target", "eot"]
    assert create_attack("fgsm", loss="authors_ref").tag == "fgsm@0.01,loss=authors_ref"


def test_the_torch_free_catalog_matches_the_registered_attacks():
    """robustdrive.attacks.catalog (the CLI's --method table) names every registered attack with its
    config's parameters, in field order, with the config's defaults, and the choices the attacks accept."""
    import dataclasses

    from robustdrive.attacks import LOSSES, attack_class, catalog
    from robustdrive.attacks.dot import FIT_PRESETS, PRESETS
    from robustdrive.attacks.losses import TARGETS

    assert catalog.attack_names() == list_attacks()
    for info in catalog.ATTACKS:
        fields = dataclasses.fields(attack_class(info.name).Config)
        assert list(info.params) == [f.name for f in fields], info.name
        assert {k: p.default for k, p in info.params.items()} == {f.name: f.default for f in fields}, info.name
    assert (catalog.LOSS_CHOICES, catalog.TARGET_CHOICES, catalog.PRESET_CHOICES) == (LOSSES, TARGETS, PRESETS)
    assert catalog.FIT_CHOICES == tuple(FIT_PRESETS)
    from robustdrive.attacks import auto

    assert (catalog.ENSEMBLE_CHOICES, catalog.DAMAGE_CHOICES) == (tuple(auto.PRESETS), auto.DAMAGES)


def test_the_catalog_imports_no_torch():
    import subprocess
    import sys

    code = "import sys, robustdrive.attacks.catalog, robustdrive.cli; assert 'torch' not in sys.modules"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
