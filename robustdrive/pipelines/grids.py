"""Running a named grid (``robustdrive bench --grid NAME``): every cell of
:mod:`robustdrive.bench.grids` evaluated into one resumable run directory, after training a zoo
model that has no checkpoint yet (as the shipped zoo was trained: on DAgger rounds it drives
itself) and fitting a Dot sticker that is missing — the flow that trains, fits and drives, so it
sits above bench, training and attacks."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robustdrive.bench.evaluate import Evaluation, evaluate
from robustdrive.bench.grids import REPS, Cell, cell_run, grid_cells


@dataclass
class GridResult:
    """What a grid run produced."""

    cells: list[Cell]
    runs: list[Evaluation] = field(default_factory=list)
    skipped: list[tuple[Cell, str]] = field(default_factory=list)  # cells not run, with the reason

    @property
    def run_dirs(self) -> list[Path]:
        return [r.run_dir for r in self.runs]

    @property
    def failed(self) -> int:
        return sum(len(r.failed) for r in self.runs)


def run_grid(name: str, out: str | Path, *, reps: int = REPS, seed: int = 0, max_routes: int | None = None,
             suite: str | None = None, models: list[str] | None = None, attacks: list[str] | None = None,
             tables: list[str] | None = None, executor: str = "process",
             workers: int | None = None, address: str | None = None, train_missing: bool = True,
             data: str = "data/train", progress: bool = True, log: Callable[[str], None] = print) -> GridResult:
    """Run every cell of grid ``name`` into ``out`` (see the module docstring). A model without a
    checkpoint is trained first as the zoo was when ``train_missing`` (:func:`train_like_zoo`,
    round 0 on ``data``), and skipped with a note otherwise; ``max_routes`` keeps the first routes
    of each suite; ``suite``, ``models``, ``attacks`` and ``tables`` narrow the grid
    (:func:`grid_cells`)."""
    from robustdrive.models import load_model
    from robustdrive.models.zoo import MissingCheckpointError
    from robustdrive.pipelines.dots import sticker_for

    out = Path(out)
    cells = grid_cells(name, suite=suite, models=models, attacks=attacks, tables=tables)
    refuse_stale_stickers(cells)
    result = GridResult(cells)
    missing: dict[str, str] = {}
    for i, cell in enumerate(cells, 1):
        if cell.model in missing:
            result.skipped.append((cell, missing[cell.model]))
            continue
        try:
            load_model(cell.model)
        except MissingCheckpointError as exc:
            if not train_missing:
                missing[cell.model] = f"no checkpoint ({exc})"
                result.skipped.append((cell, missing[cell.model]))
                log(f"[{i}/{len(cells)}] skip {cell.model}: no checkpoint (rerun without --no-train to train it)")
                continue
            train_like_zoo(cell.model, data, executor=executor, workers=workers, address=address, progress=progress, log=log)
        attack, routes, run_dir, _ = cell_run(cell, out, seed, max_routes, lambda m, fit: sticker_for(m, fit=fit, progress=progress))
        log(f"[{i}/{len(cells)}] {cell.table}: {cell.model} {attack.tag if attack else 'clean'} on {cell.suite} -> {run_dir}")
        result.runs.append(evaluate(cell.model, cell.suite, attack=attack, routes=routes, reps=reps, seed=seed,
                                    executor=executor, workers=workers, address=address, out=run_dir, progress=progress))
    return result


def refuse_stale_stickers(cells: list[Cell]) -> None:
    """:class:`~robustdrive.attacks.dot.StaleStickerError` naming every Dot sticker of ``cells`` fitted
    to other weights than its model's checkpoint, before any cell is driven (a missing sticker is
    fitted when its cell comes)."""
    from robustdrive.attacks.dot import StaleStickerError, stale_error, sticker_path

    recipes = {(c.model, c.attack["params"].get("fit", "robustdrive")) for c in cells
               if c.attack is not None and c.attack["name"] == "dot" and not {"path", "sticker"} & set(c.attack["params"])}
    stale = [err for m, fit in sorted(recipes) if (p := sticker_path(m, fit=fit)).is_file() and (err := stale_error(p, m, fit))]
    if stale:
        reason, refit = "; ".join(e.reason for e in stale), "; ".join(e.refit for e in stale)
        raise StaleStickerError(f"{len(stale)} Dot sticker(s) would attack a model with a sticker fitted to other weights: "
                                f"{reason}. Fit them for these checkpoints first: {refit}", reason, refit)


def train_like_zoo(model: str, data: str, *, executor: str = "process", workers: int | None = None,
                   address: str | None = None, progress: bool = True, log: Callable[[str], None] = print,
                   **schedule: Any) -> Path:
    """Train ``model`` as the shipped zoo is trained: ``robustdrive dagger`` (round 0 on the expert's
    ``data``, then the zoo's rounds that the model drives itself, each training its shipped card's
    epochs, or the pcsg recipe's for a row without one, as the paper trains its ablation rows), the
    schedule under ``runs/dagger/<model>`` (rerunning resumes it), published into the zoo that trained
    models go to: ``$ROBUSTDRIVE_HOME`` when set, else the working directory (``models/`` and the
    rounds' provenance in ``dagger/``). ``schedule``: other
    :class:`~robustdrive.pipelines.dagger.DaggerConfig` fields than the zoo's (``rounds``,
    ``epochs``, ...). The published weights."""
    import os

    from robustdrive.config import HOME_ENV
    from robustdrive.pipelines.dagger import DaggerConfig, publish, run_dagger

    if not (Path(data) / "manifest.json").exists():
        raise ValueError(f"{model} has no checkpoint and there is no training data in {data}; collect it with: "
                         f"robustdrive collect --suite train --frames 14400 --shard-frames 300 --out {data}")
    cfg = DaggerConfig(model=model, data=str(data), out=str(Path("runs") / "dagger" / model), **schedule)
    zoo = Path(os.environ.get(HOME_ENV) or ".")
    log(f"training {model} on DAgger rounds it drives ({', '.join(map(str, cfg.rounds))} frames) into {cfg.out}, "
        f"published into {zoo / 'models'}")
    result = run_dagger(cfg, executor=executor, workers=workers, address=address, progress=progress, log=log)
    return publish(result, zoo)[0]
