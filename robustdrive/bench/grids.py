"""Named benchmark grids (``robustdrive bench --grid NAME``): sets of (model, attack, suite) cells
run through :func:`~robustdrive.bench.evaluate.evaluate`, one resumable run directory a cell.

* ``paper``: the analogues of the paper's four tables — T1 every zoo model (``lav`` standing for
  the paper's LAV) clean on ``long``;
  T2 the same on ``dense``, with ``wor`` (standing for the paper's WOR, which has a Longest6 row
  only) beside them; T3 the ``pcsg`` ablations (No CSG, No Penalty, the six lambda rows)
  on ``long``; T4 ``pcsg``, ``transfuser_plus``, ``interfuser_pid`` (the paper's "Interfuser*":
  InterFuser's network with P-CSG's PID controller) clean, under FGSM eps 0.01 with the authors'
  objective (``loss=authors_ref``: away from their fixed reference trajectory, no label), under
  FGSM eps 0.01 as an informed attacker (``expert_l1``: away from the privileged expert's plan,
  its own row), under random-sign noise of that eps (the FGSM rows' control: what the gradient
  adds), under the Dot sticker fitted as the authors fit theirs (``fit=authors``: plain gradient
  steps on the model's whole training loss) and under robustdrive's fit (Adam on the waypoint
  objective, its own row) on ``long``.
* ``curve``: ``pcsg`` under FGSM, PGD-10 and random-sign noise at eps 0, 0.002 .. 0.05 on ``long``.
* ``attacks``: every zoo model (``wor`` included) under every attack and control on ``long``.
* ``ablation``: table 3 alone.
* ``eot``: ``pcsg`` and ``pcsg_sampled`` (its weights sampling their latent on every forward pass,
  as the official agent drives) clean and under the authors' FGSM eps 0.01 on ``long``, the
  sampled model also with each gradient averaged over ``EOT_DRAWS`` draws of its latent (EOT):
  whether a robustness the sampling shows is gradient masking.

A cell's directory is ``<out>/<model>-<attack>-<suite>-<hash8>``, the name ``robustdrive eval``
and ``attack`` give the same run, so a cell already run by hand is picked up and a rerun of the
grid resumes instead of recomputing.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robustdrive.bench.evaluate import locate_run, run_config, under_profile
from robustdrive.config import HOME_ENV, artifact_dirs
from robustdrive.numerics import PROFILES

ZOO = ("pcsg", "transfuser", "transfuser_plus", "interfuser", "latefusion", "lav", "pcsg_no_csg", "pcsg_no_penalty")
LONGEST6_ONLY = ("wor",)  # zoo models whose original the paper reports on Longest6 (Table 2) alone
LAMBDA_ROWS = ("pcsg_lambda1_0.3", "pcsg_lambda1_0.7", "pcsg_lambda2_0.03", "pcsg_lambda2_0.07", "pcsg_lambda3_0.3", "pcsg_lambda3_0.7")
ABLATION = ("pcsg", "pcsg_no_csg", "pcsg_no_penalty", *LAMBDA_ROWS)
TABLE4_MODELS = ("pcsg", "transfuser_plus", "interfuser_pid")  # the paper's Interfuser* drives with P-CSG's PID
EOT_DRAWS = 4  # draws of pcsg_sampled's latent per FGSM gradient in the eot grid (each costs a forward and backward pass)
CURVE_EPS = (0.0, 0.002, 0.005, 0.01, 0.02, 0.05)
REPS = 3  # repetitions per route, as the paper's tables (mean ± std over 3 runs)
FGSM = {"name": "fgsm", "params": {"eps": 0.01, "loss": "authors_ref"}}  # the authors' FGSM (the paper's Table 4)
FGSM_INFORMED = {"name": "fgsm", "params": {"eps": 0.01, "loss": "expert_l1"}}  # reads the expert's plan every frame
NOISE = {"name": "noise", "params": {"eps": 0.01}}  # random-sign noise of the FGSM's eps: the gradient attacks' control
DOT = {"name": "dot", "params": {"fit": "robustdrive"}}  # the model's committed (or freshly fitted) sticker, resolved per model
DOT_AUTHORS = {"name": "dot", "params": {"fit": "authors"}}  # its sticker fitted as the P-CSG authors fit theirs (the paper's Dot)
ATTACKS = (FGSM, FGSM_INFORMED, {"name": "pgd", "params": {"eps": 0.01, "steps": 10}}, {"name": "rfgsm", "params": {"eps": 0.01}}, DOT,
           NOISE, {"name": "random_dots", "params": {}},
           *({"name": c, "params": {"severity": 3}} for c in ("gaussian_noise", "blur", "brightness", "contrast", "fog")))


@dataclass(frozen=True)
class Cell:
    """One run of a grid."""

    table: str  # which table of the grid it belongs to, e.g. "T4"
    model: str
    suite: str
    attack: dict[str, Any] | None = None  # Attack.to_spec()-like {"name", "params"}; None = clean

    @property
    def attack_name(self) -> str:
        """The attack's registry name, "clean" for a clean cell (what ``--attacks`` selects by)."""
        return self.attack["name"] if self.attack else "clean"


def _paper() -> list[Cell]:
    cells = [Cell("T1", m, "long") for m in ZOO] + [Cell("T2", m, "dense") for m in (*ZOO, *LONGEST6_ONLY)]
    cells += [Cell("T3", m, "long") for m in ABLATION]
    cells += [Cell("T4", m, "long", a) for m in TABLE4_MODELS for a in (None, FGSM, FGSM_INFORMED, NOISE, DOT_AUTHORS, DOT)]
    return cells


def _curve() -> list[Cell]:
    return [Cell("curve", "pcsg", "long", {"name": name, "params": {"eps": eps, **extra}})
            for name, extra in (("fgsm", {}), ("pgd", {"steps": 10}), ("noise", {})) for eps in CURVE_EPS]


def _attacks() -> list[Cell]:
    return [Cell("attacks", m, "long", a) for m in (*ZOO, *LONGEST6_ONLY) for a in (None, *ATTACKS)]


def _ablation() -> list[Cell]:
    return [Cell("T3", m, "long") for m in ABLATION]


def _eot() -> list[Cell]:
    plain, eot = ({"name": "fgsm", "params": {**FGSM["params"], "eot": n}} for n in (1, EOT_DRAWS))  # eot=1: the paper grid's FGSM run
    return [Cell("eot", m, "long", a) for m, attacks in (("pcsg", (None, plain)), ("pcsg_sampled", (None, plain, eot))) for a in attacks]


GRIDS: dict[str, Callable[[], list[Cell]]] = {"paper": _paper, "curve": _curve, "attacks": _attacks, "ablation": _ablation, "eot": _eot}


def list_grids() -> list[str]:
    return list(GRIDS)


def cell_selector(cell: Cell, among: list[Cell]) -> str:
    """What ``--attacks`` names ``cell`` by in a grid of cells ``among``: its attack's name, with
    ``:param=value`` for each parameter on which the grid's cells of that attack differ
    (``fgsm:loss=authors_ref`` and ``fgsm:loss=expert_l1`` in the paper grid; a plain ``pgd``
    where the grid has one PGD)."""
    if cell.attack is None:
        return "clean"
    same = [c.attack["params"] for c in among if c.attack and c.attack["name"] == cell.attack["name"]]
    varying = [k for k in dict.fromkeys(k for params in same for k in params)
               if len({json.dumps(params.get(k), sort_keys=True) for params in same}) > 1]
    return ":".join([cell.attack["name"], *(f"{k}={cell.attack['params'].get(k)}" for k in varying)])


def _selects(selector: str, cell: Cell) -> bool:
    """Whether ``--attacks`` entry ``selector`` (a name, or ``name:param=value[:...]``) takes ``cell``."""
    name, *options = selector.split(":")
    if cell.attack_name != name:
        return False
    params = cell.attack["params"] if cell.attack else {}
    return all(str(params.get(k)) == v for k, _, v in (o.partition("=") for o in options))  # as cell_selector writes them


def grid_cells(name: str, *, suite: str | None = None, models: list[str] | None = None,
               attacks: list[str] | None = None, tables: list[str] | None = None) -> list[Cell]:
    """The distinct cells of grid ``name`` (a cell in two tables runs once, under the first),
    optionally on another ``suite`` or restricted to ``models``, to ``attacks`` (names; "clean" for
    the clean cells, or :func:`cell_selector`'s ``name:param=value`` for one variant) and to
    ``tables`` (e.g. ``["T4"]``: its cells all run, those it shares too). A name the grid does not
    have, or names that select no cell together, is a ``ValueError`` naming what the grid has."""
    if name not in GRIDS:
        raise ValueError(f"unknown grid {name!r}; valid grids: {', '.join(GRIDS)}")
    every = GRIDS[name]()
    variants: dict[str, list[str]] = {}  # attack name -> the selectors of its variants, where it has several
    for c in every:
        variants.setdefault(c.attack_name, [])
        if (selector := cell_selector(c, every)) != c.attack_name and selector not in variants[c.attack_name]:
            variants[c.attack_name].append(selector)
    valid = {"model": list(dict.fromkeys(c.model for c in every)),
             "attack": [f"{a} ({' or '.join(v)})" if v else a for a, v in variants.items()],
             "table": list(dict.fromkeys(c.table for c in every))}
    unknown = {"model": [m for m in models or () if m not in valid["model"]],
               "attack": [a for a in attacks or () if not any(_selects(a, c) for c in every)],
               "table": [t for t in tables or () if t not in valid["table"]]}
    for what, names in unknown.items():
        if names:
            raise ValueError(f"grid {name!r} has no {what} {', '.join(map(repr, names))}; its {what}s: {', '.join(valid[what])}")
    out, seen = [], set()
    for c in every:
        if suite:
            c = Cell(c.table, c.model, suite, c.attack)
        if models and c.model not in models:
            continue
        if attacks and not any(_selects(a, c) for a in attacks):
            continue
        if tables and c.table not in tables:
            continue
        key = (c.model, c.suite, json.dumps(c.attack, sort_keys=True))
        if key not in seen:
            seen.add(key)
            out.append(c)
    if not out:
        asked = " and ".join(f"{what} {', '.join(values)}" for what, values in (("model", models), ("attack", attacks), ("table", tables)) if values)
        theirs = dict.fromkeys(f"{c.attack_name} on {c.suite} ({c.table})"
                               for c in every if not models or c.model in models)
        raise ValueError(f"grid {name!r} has no cell with {asked}; "
                         f"{'the cells of ' + ', '.join(models) if models else 'its cells'}: {', '.join(theirs)}")
    return out


def cell_matches(cell: Cell, model: str, suite: str, attack_name: str, attack_params: dict[str, Any]) -> bool:
    """Whether episodes of ``model`` on ``suite`` under that attack (``"clean"``, ``{}`` for none)
    are this cell's: the cell's attack params must all agree, a parameter the episodes leave out
    at its default (a Dot cell's sticker is resolved per model, so any sticker of its fit recipe
    matches)."""
    from robustdrive.attacks.catalog import attack_info

    if (cell.model, cell.suite) != (model, suite):
        return False
    if cell.attack is None:
        return attack_name == "clean"
    if attack_name != cell.attack["name"]:
        return False
    defaults = attack_info(attack_name).params
    return all(attack_params.get(k, defaults[k].default) == v for k, v in cell.attack["params"].items())


def planned_episodes(cell: Cell, reps: int, max_routes: int | None = None) -> int:
    """Episodes of ``cell`` at ``reps`` repetitions of (the first ``max_routes``) routes of its suite."""
    from robustdrive.sim.routes import load_suite

    return len(load_suite(cell.suite).routes[:max_routes]) * reps


def cell_run(cell: Cell, out: Path, seed: int, max_routes: int | None,
              dot_sticker: Callable[[str, str], Path]) -> tuple[Any, list[str] | None, Path, dict[str, Any]]:
    """(attack or None, the routes to drive (None: every route of the suite), run directory, run
    header) of ``cell``; ``dot_sticker(model, fit)`` gives the sticker of a Dot cell that names none."""
    from robustdrive.attacks import create_attack
    from robustdrive.models.zoo import model_identity, read_card
    from robustdrive.sim.routes import load_suite

    attack = None
    if cell.attack is not None:
        params = dict(cell.attack["params"])
        if cell.attack["name"] == "dot" and "path" not in params and "sticker" not in params:
            params["path"] = str(dot_sticker(cell.model, params.get("fit", "robustdrive")))
        attack = create_attack(cell.attack["name"], params)
    every = [r.id for r in load_suite(cell.suite).routes]
    routes = every[:max_routes] if max_routes else None
    card = read_card(cell.model)
    config = run_config(cell.model, cell.suite, routes or every, seed, "lb1", attack, model_identity(card) if card else None)
    return attack, routes, *locate_run(config, root=out)


@dataclass(frozen=True)
class CellStatus:
    """Where one cell of a grid stands in a grid directory."""

    cell: Cell
    run_dir: Path | None  # None while it cannot be named (no checkpoint or no sticker yet)
    done: int  # finished episodes among the planned ones
    planned: int  # routes x repetitions
    note: str = ""  # why there is no run directory (no checkpoint, no sticker, a stale sticker), or where the
    # same cell ran under another numeric profile (another run: an episode's numerics are part of its identity)
    done_elsewhere: int = 0  # the most finished episodes of the cell under another numeric profile


def grid_status(name: str, out: str | Path, *, reps: int = REPS, seed: int = 0, max_routes: int | None = None,
                suite: str | None = None, models: list[str] | None = None,
                attacks: list[str] | None = None, tables: list[str] | None = None) -> list[CellStatus]:
    """What :func:`run_grid` with the same arguments would find done in ``out``, cell by cell,
    without running, training or fitting anything. Under a user zoo (``$ROBUSTDRIVE_HOME``) a cell
    whose model has no checkpoint there says so: it would drive the shipped one."""
    from robustdrive.attacks.dot import StaleStickerError, stale_error, sticker_path
    from robustdrive.bench.store import read_run
    from robustdrive.models.zoo import checkpoint_paths, read_card

    def finished(run_dir: Path) -> int:
        if not (run_dir / "episodes.jsonl").is_file():
            return 0
        return sum(r.ok and r.spec.repetition < reps for r in read_run(run_dir).results)

    def committed_sticker(model: str, fit: str) -> Path:
        path = sticker_path(model, fit=fit)
        if not path.is_file():
            raise FileNotFoundError(path)
        if err := stale_error(path, model, fit):
            raise err
        return path

    home = artifact_dirs("models")[0] if os.environ.get(HOME_ENV) else None

    def outside_home(model: str) -> str:
        """A note for a cell that a user zoo would drive with a shipped checkpoint (none of its own there)."""
        card = checkpoint_paths(model)[1]
        return "" if home is None or card.parent.resolve() == home.resolve() else f"{model}'s checkpoint from {card.parent}, none in {home}"

    out, status = Path(out), []
    for cell in grid_cells(name, suite=suite, models=models, attacks=attacks, tables=tables):
        planned = planned_episodes(cell, reps, max_routes)
        if read_card(cell.model) is None:
            status.append(CellStatus(cell, None, 0, planned, "no checkpoint (bench trains it)"))
            continue
        try:
            _, _, run_dir, config = cell_run(cell, out, seed, max_routes, committed_sticker)
        except FileNotFoundError:
            status.append(CellStatus(cell, None, 0, planned, "no sticker (bench fits it)"))
            continue
        except StaleStickerError as exc:
            status.append(CellStatus(cell, None, 0, planned, f"stale sticker (bench refuses it; refit: {exc.refit})"))
            continue
        done, elsewhere = finished(run_dir), []
        if done < planned:
            others = {p: under_profile(config, p) for p in PROFILES}
            dirs = [(p, locate_run(other, root=out)[0]) for p, other in others.items() if other != config]
            elsewhere = [(p, d, n) for p, d in dirs if (n := finished(d))]
        note = "; ".join([*filter(None, [outside_home(cell.model)]),
                          *(f"{n}/{planned} under the {p} numeric profile in {d}" for p, d, n in elsewhere)])
        status.append(CellStatus(cell, run_dir, done, planned, note, max((n for *_, n in elsewhere), default=0)))
    return status
