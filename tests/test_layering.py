"""The one-way layering of the package (README, Layout): every import between robustdrive's parts,
module-level or inside a function, runs along an allowed arrow."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "robustdrive"
ALLOWED: dict[str, set[str] | None] = {  # part -> the parts it may import (None: any)
    "cli": None, "__init__": None, "__main__": None,
    "pipelines": {"report", "bench", "training", "attacks", "models", "sim", "scoring", "parallel", "config", "numerics"},
    "report": {"bench", "scoring", "config"},
    "bench": {"parallel", "sim", "models", "attacks", "scoring", "config", "numerics"},
    "training": {"bench", "parallel", "sim", "models", "config"},
    "attacks": {"models", "config"},
    "models": {"sim", "config"},
    "parallel": {"config", "numerics"},
    "sim": {"scoring", "config"},
    "scoring": set(),
    "config": set(),
    "numerics": set(),
}


def _part(rel: tuple[str, ...]) -> str:
    """The part a module belongs to: its top-level subpackage, or a top-level module's name."""
    return rel[0].removesuffix(".py")


def arrows(package: Path) -> list[tuple[str, str, str]]:
    """(module path, its part, the part it imports) for every import between two parts."""
    found = []
    for f in sorted(package.rglob("*.py")):
        rel = f.relative_to(package).parts
        src, pkg = _part(rel), ["robustdrive", *rel[:-1]]
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = pkg[: len(pkg) - node.level + 1] if node.level else []
                names = [".".join([*base, *([node.module] if node.module else [])])]
            else:
                continue
            for name in names:
                parts = name.split(".")
                if parts[0] == "robustdrive" and len(parts) > 1 and parts[1] != src:
                    found.append((str(f.relative_to(package.parent)), src, parts[1]))
    return found


def against_layering(package: Path) -> list[str]:
    """Each arrow the layering does not allow, and each part it does not place."""
    bad = []
    for where, src, dst in arrows(package):
        if src not in ALLOWED or dst not in ALLOWED:
            bad.append(f"{where}: {src} -> {dst} (a part the layering does not place)")
        elif ALLOWED[src] is not None and dst not in ALLOWED[src]:
            bad.append(f"{where}: {src} -> {dst}")
    return bad


def test_every_import_runs_along_the_layering():
    assert against_layering(PACKAGE) == []


def test_every_part_on_disk_is_placed():
    parts = {_part(p.relative_to(PACKAGE).parts) for p in PACKAGE.rglob("*.py")}
    assert parts <= set(ALLOWED), f"unplaced parts: {sorted(parts - set(ALLOWED))}"


@pytest.mark.parametrize("source", [
    "from robustdrive.sim.town import make_town\n",  # module level
    "def f():\n    from robustdrive.models import load_model\n",  # inside a function
    "from ..attacks import create_attack\n",  # relative
])
def test_a_planted_arrow_against_the_layering_is_caught(tmp_path, source):
    pkg = tmp_path / "robustdrive"
    (pkg / "report").mkdir(parents=True)
    (pkg / "report" / "bad.py").write_text(source)
    (pkg / "sim").mkdir()
    (pkg / "sim" / "town.py").write_text("from robustdrive.scoring import x\n")  # allowed
    assert len(against_layering(pkg)) == 1 and "robustdrive/report/bad.py: report -> " in against_layering(pkg)[0]


def test_the_executors_stay_generic(tmp_path):
    """parallel runs any picklable task: importing the harness whose episodes it runs is caught."""
    pkg = tmp_path / "robustdrive"
    (pkg / "parallel").mkdir(parents=True)
    (pkg / "parallel" / "executors.py").write_text("from robustdrive.config import config_hash\n")  # allowed
    (pkg / "parallel" / "bad.py").write_text("from robustdrive.bench.spec import EpisodeResult\n")
    assert against_layering(pkg) == ["robustdrive/parallel/bad.py: parallel -> bench"]
