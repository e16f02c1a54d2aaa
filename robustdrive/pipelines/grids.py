"""Running a named grid (``robustdrive bench --grid NAME``): every cell of
:mod:`robustdrive.bench.grids` evaluated into one resumable run directory, after training a zoo
model that has no checkpoint yet (with the shipped recipe) and fitting a Dot sticker that is
missing — the flow that trains, fits and drives, so it sits above bench, training and attacks."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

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
    checkpoint is trained first with the zoo's recipe when ``train_missing`` (on ``data``), and
    skipped with a note otherwise; ``max_routes`` keeps the first routes of each suite; ``suite``,
    ``models``, ``attacks`` and ``tables`` narrow the grid (:func:`grid_cells`)."""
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
            train_like_zoo(cell.model, data, progress=progress, log=log)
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


def train_like_zoo(model: str, data: str, *, progress: bool = True, log: Callable[[str], None] = print) -> None:
    """Train ``model`` into the zoo with the recipe of the shipped ``pcsg`` card (same data, with
    its aggregated DAgger directories, epochs, batch, learning rate and seed), as the paper trains
    its ablation rows."""
    from robustdrive.models.zoo import read_card
    from robustdrive.training.trainer import TrainConfig, train

    if not (Path(data) / "manifest.json").exists():
        raise ValueError(f"{model} has no checkpoint and there is no training data in {data}; collect it with: "
                         f"robustdrive collect --suite train --frames 14400 --shard-frames 300 --out {data}")
    recipe = (read_card("pcsg") or {}).get("training", {}).get("config", {})
    cfg = TrainConfig(model=model, data=data, extra_data=tuple(recipe.get("extra_data", ())),
                      epochs=int(recipe.get("epochs", 8)), batch=int(recipe.get("batch", 32)),
                      lr=float(recipe.get("lr", 1e-3)), seed=int(recipe.get("seed", 0)),
                      val_fraction=float(recipe.get("val_fraction", 0.2)), threads=1)
    log(f"training {model}: {cfg}")
    train(cfg, progress=progress, command=f"robustdrive train --model {model} --data {data} --epochs {cfg.epochs} --batch "
                                          f"{cfg.batch} --lr {cfg.lr} --out models --seed {cfg.seed} --val-fraction {cfg.val_fraction} --threads 1")
