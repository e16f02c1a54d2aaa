"""robustdrive.config's artifact lookup: a user directory ($ROBUSTDRIVE_HOME, ``robustdrive --home``)
beats the installed package's copy, which beats the source checkout's; and the wheel carries the zoo."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cli_runner import cli

from robustdrive import config
from robustdrive.config import HOME_ENV, ZOO_ENV, artifact_dir, artifact_dirs, find_artifact
from robustdrive.models import load_model
from robustdrive.models.zoo import checkpoint_paths

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def layout(tmp_path, monkeypatch):
    """A package copy and a checkout copy of the models, each holding a.json; only the checkout has b.json."""
    package, checkout = tmp_path / "site" / "robustdrive" / "zoo", tmp_path / "src" / "models"
    for d in (package, checkout):
        d.mkdir(parents=True)
        (d / "a.json").write_text("{}")
    (checkout / "b.json").write_text("{}")
    (checkout.parent / "pyproject.toml").write_text("")
    monkeypatch.setattr(config, "_SHIPPED", {"models": (package, checkout), "dots": ()})
    monkeypatch.setattr(config, "_PACKAGE", tmp_path / "src" / "robustdrive")
    monkeypatch.delenv(HOME_ENV, raising=False)
    monkeypatch.delenv(ZOO_ENV, raising=False)
    return tmp_path, package, checkout


def test_the_package_copy_beats_the_checkout_and_the_user_directory_beats_both(layout, monkeypatch):
    tmp_path, package, checkout = layout
    assert artifact_dirs("models") == [package, checkout]
    assert find_artifact("models", "a.json") == package / "a.json"
    assert find_artifact("models", "b.json") == checkout / "b.json"
    assert find_artifact("models", "new.json") == package / "new.json" == artifact_dir("models") / "new.json"
    home = tmp_path / "home"
    (home / "models").mkdir(parents=True)
    (home / "models" / "a.json").write_text("{}")
    monkeypatch.setenv(HOME_ENV, str(home))
    assert artifact_dirs("models") == [home / "models", package, checkout]
    assert find_artifact("models", "a.json") == home / "models" / "a.json"
    assert find_artifact("models", "b.json") == checkout / "b.json", "what the user directory lacks comes from the shipped zoo"
    assert artifact_dir("models") == home / "models", "new artifacts go to the user directory"


def test_a_models_directory_without_a_checkout_beside_it_is_not_the_zoo(layout):
    _, package, checkout = layout
    (checkout.parent / "pyproject.toml").unlink()  # e.g. some other project's top-level site-packages/models
    assert artifact_dirs("models") == [package]


def test_an_unknown_kind_names_the_valid_ones():
    with pytest.raises(ValueError, match="unknown artifact kind 'weights'; valid kinds: models, dots"):
        artifact_dirs("weights")


def test_load_model_reads_a_checkpoint_from_the_user_directory_first(tmp_path, monkeypatch):
    shipped_weights, shipped_card = checkpoint_paths("latefusion")
    (tmp_path / "models").mkdir()
    for f in (shipped_weights, shipped_card):
        shutil.copy(f, tmp_path / "models" / f.name)
    monkeypatch.setenv(HOME_ENV, str(tmp_path))
    assert checkpoint_paths("latefusion") == (tmp_path / "models" / "latefusion.safetensors", tmp_path / "models" / "latefusion.json")
    assert checkpoint_paths("pcsg")[1] == shipped_card.parent / "pcsg.json"
    assert load_model("latefusion").identity["weights_sha256"] == load_model(str(shipped_weights)).identity["weights_sha256"]


def test_zoo_names_where_it_looks_and_home_puts_a_directory_first(capsys, tmp_path, monkeypatch):
    monkeypatch.delenv(HOME_ENV, raising=False)
    code, out, _ = cli(capsys, "zoo")
    assert code == 0 and f"checkpoints from: {ROOT / 'models'} (first match wins" in out
    monkeypatch.setenv(HOME_ENV, "")  # restored after the test: --home sets it for the process (and its workers)
    code, out, _ = cli(capsys, "--home", str(tmp_path), "zoo")
    assert code == 0 and f"checkpoints from: {tmp_path / 'models'}, {ROOT / 'models'} (" in out


def test_the_wheel_carries_the_zoo_and_every_package():
    """pyproject maps the checkout's models/ and attacks/dots/ into the package as robustdrive/zoo
    and robustdrive/dots, with the weights, cards and stickers, and lists every committed package
    (setuptools would drop one silently)."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert tool["package-dir"] == {"robustdrive.zoo": "models", "robustdrive.dots": "attacks/dots"}
    assert {"*.safetensors", "*.json"} <= set(tool["package-data"]["robustdrive.zoo"])
    assert {"*.json", "*.png"} <= set(tool["package-data"]["robustdrive.dots"])
    tracked = subprocess.run(["git", "ls-files", "robustdrive"], cwd=ROOT, capture_output=True, text=True)
    if tracked.returncode != 0:
        pytest.skip("not a git checkout")
    committed = {".".join(Path(f).parent.parts) for f in tracked.stdout.split() if f.endswith("__init__.py")}
    data_dirs = {"robustdrive.dots", "robustdrive.sim.suites", "robustdrive.zoo"}
    assert set(tool["packages"]) == committed | data_dirs


def test_robustdrive_zoo_is_the_whole_zoo(layout, monkeypatch):
    tmp_path, _, _ = layout
    monkeypatch.setenv(HOME_ENV, str(tmp_path / "home"))
    monkeypatch.setenv(ZOO_ENV, str(tmp_path / "isolated"))
    assert artifact_dirs("models") == [tmp_path / "isolated"] and find_artifact("models", "b.json") == tmp_path / "isolated" / "b.json"


def test_a_wheel_install_finds_the_zoo_and_the_stickers_from_any_directory(tmp_path):
    """A non-editable install (the wheel built from a copy of this checkout, installed into a
    directory of its own) run from elsewhere reads the checkpoints and the stickers it carries."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    for name in ("robustdrive", "models", "attacks"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "wheel"), str(src)], check=True)
    (wheel,) = (tmp_path / "wheel").glob("robustdrive-*.whl")
    subprocess.run([*pip, "install", "--no-deps", "--target", str(tmp_path / "site"), str(wheel)], check=True)
    probe = ("import robustdrive; from robustdrive.attacks.dot import sticker_path, Dot; from robustdrive.models import load_model; "
             "from robustdrive.models.zoo import checkpoint_paths; "
             "print(robustdrive.__file__, sticker_path('pcsg'), checkpoint_paths('latefusion')[0], Dot.load(sticker_path('pcsg')).sticker.n_dots, "
             "load_model('latefusion').name)")
    env = {k: v for k, v in os.environ.items() if k not in (HOME_ENV, ZOO_ENV)} | {"PYTHONPATH": str(tmp_path / "site")}
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True, check=True).stdout.split()
    site = tmp_path / "site" / "robustdrive"
    assert out == [str(site / "__init__.py"), str(site / "dots" / "pcsg.json"), str(site / "zoo" / "latefusion.safetensors"), "9", "latefusion"]


def test_an_atomic_write_that_fails_leaves_the_old_file_whole(tmp_path):
    from robustdrive.config import atomic_write

    target = tmp_path / "card.json"
    assert atomic_write(target, lambda tmp: tmp.write_text("old")) == target and target.read_text() == "old"

    def half_written(tmp: Path) -> None:
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, half_written)
    assert target.read_text() == "old", "a reader never sees the half-written file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["card.json"], "nor its temporary file"
    atomic_write(target, lambda tmp: tmp.write_text("new"))
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["card.json"]
