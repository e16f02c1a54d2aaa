"""Train a model the zoo's way on DAgger rounds that **it** drove: round 0 on the expert's drives,
then each round the latest checkpoint drives the training towns while the expert labels its states,
and the model is retrained from scratch on everything collected so far (Ross et al. 2011).

The shipped zoo aggregated two rounds that P-CSG drove for every model, so each baseline was
corrected on another model's mistakes; ``robustdrive dagger --model M`` gives ``M`` its own rounds
under the same data budget (the frames per round of the shipped cards). Every step resumes: a data
directory or a checkpoint that is complete is reused, a partial one continues, and one made with
other settings is refused by ``collect`` / ``train`` with their own errors. Layout of ``out``::

    <out>/r0/<model>.safetensors      round-0 model (the expert's data only)
    <out>/round1/                     data driven by r0, labelled by the expert
    <out>/r1/<model>.safetensors      retrained on data + round1
    ...                               the last r<K> is the result; its card lists each round's driver

:func:`publish` stages a finished schedule into a zoo directory (``robustdrive dagger --publish``)::

    <zoo>/models/<model>.safetensors, .json   r<K>: what ``--home <zoo>`` drives
    <zoo>/dagger/<model>/r<k>.json            the card of each round's driver (its weights' SHA-256)
    <zoo>/dagger/<model>/round<k>.manifest.json   each round's data manifest (its driver's SHA-256)

so the provenance of every round is committed without its data (60 MiB a model).

Each training runs the epochs of the model's shipped card (its recipe: 6 for pcsg, 4 for the two
heavier baselines, ...) unless told otherwise. A model that drives by decode thresholds on an
object density map (``interfuser``) has them chosen on the round's held-out routes after each
training, before it drives, as the shipped one was (robustdrive.training.calibrate).

``wor`` learns from action values, not from the expert's labels: each of its trainings is WOR's
recipe (robustdrive.training.rails.train_wor) on the data and the rounds so far, every round
replayed with the learner that drove it to compute its values on rails (``<dir>/wor_q``; round
0's in ``<out>/wor_q``).
"""

from __future__ import annotations

import functools
import shlex
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from robustdrive.config import atomic_write

if TYPE_CHECKING:
    from robustdrive.training.rails import EgoFitConfig

ZOO_ROUNDS = (9600, 14400)  # frames of the shipped zoo's two DAgger rounds (models/*.json, data.extra)
DEFAULT_EPOCHS = 6  # a model without a shipped card: the pcsg recipe's


@dataclass(frozen=True)
class DaggerConfig:
    """A DAgger schedule for one model; the training fields are ``TrainConfig``'s."""

    model: str  # registry name of a trainable zoo model
    data: str  # round 0: the expert's drives (robustdrive collect --suite train)
    out: str  # rounds' data and checkpoints (see the module docstring)
    rounds: tuple[int, ...] = ZOO_ROUNDS  # frames collected in each DAgger round
    suite: str = "train"  # where the learner drives (training towns)
    shard_frames: int = 300  # most frames per (route, repetition), as the zoo's rounds
    epochs: int | None = None  # epochs of every training (each retrains from scratch); None: the shipped card's
    batch: int = 32
    lr: float = 1e-3
    seed: int = 0  # training seed; round k collects with seed k
    val_fraction: float = 0.2
    threads: int = 1
    wor_ego: EgoFitConfig | None = None  # wor only: its ego-model fit; None: the recipe's (robustdrive.training.rails)

    def __post_init__(self) -> None:
        if not self.rounds or any(isinstance(n, bool) or not isinstance(n, int) or n < 1 for n in self.rounds):
            raise ValueError(f"rounds must be positive frame counts, got {self.rounds!r}")
        if self.epochs is not None and (isinstance(self.epochs, bool) or not isinstance(self.epochs, int) or self.epochs < 1):
            raise ValueError(f"epochs must be a positive integer or None (the shipped card's), got {self.epochs!r}")

    @property
    def training_epochs(self) -> int:
        """``epochs``, else those of the model's shipped card, else :data:`DEFAULT_EPOCHS`."""
        from robustdrive.models.zoo import read_card, weights_owner

        if self.epochs is not None:
            return self.epochs
        card = read_card(weights_owner(self.model)) or {}
        return int(card.get("training", {}).get("epochs", DEFAULT_EPOCHS))


@dataclass(frozen=True)
class DaggerResult:
    """Where each round went."""

    checkpoints: list[Path]  # r0 .. rK weights; the last is the model
    rounds: list[Path]  # round1 .. roundK data directories

    @property
    def weights(self) -> Path:
        return self.checkpoints[-1]


def publish(result: DaggerResult, zoo: str | Path) -> list[Path]:
    """Copy a finished schedule's model and each round's provenance into ``zoo`` (the layout of the
    module docstring), replacing what a previous publish of the same model put there; the written
    paths. Each file is written beside its target and renamed, so a killed publish leaves the old
    file or the new one, never half of one."""
    name = result.weights.stem
    zoo = Path(zoo)
    pairs = [(result.weights, zoo / "models" / result.weights.name),
             (result.weights.with_suffix(".json"), zoo / "models" / f"{name}.json")]
    for k, (driver, data_dir) in enumerate(zip(result.checkpoints[:-1], result.rounds, strict=True), start=1):
        pairs += [(driver.with_suffix(".json"), zoo / "dagger" / name / f"r{k - 1}.json"),
                  (data_dir / "manifest.json", zoo / "dagger" / name / f"round{k}.manifest.json")]
    missing = [str(src) for src, _dst in pairs if not src.is_file()]
    if missing:
        raise FileNotFoundError(f"cannot publish {name}: the schedule is not finished ({', '.join(missing)} missing)")
    for src, dst in pairs:
        dst.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(dst, functools.partial(shutil.copyfile, src))
    return [dst for _src, dst in pairs]


def run_dagger(cfg: DaggerConfig, *, executor: str = "process", workers: int | None = None, address: str | None = None,
               progress: bool = True, log: Callable[[str], None] = print) -> DaggerResult:
    """Drive :class:`DaggerConfig`'s schedule to its end (resuming what is on disk)."""
    from robustdrive.training.collect import CollectConfig, collect
    from robustdrive.training.trainer import TrainConfig, train

    out = Path(cfg.out)
    epochs = cfg.training_epochs
    checkpoints: list[Path] = []
    rounds: list[Path] = []
    for k in range(len(cfg.rounds) + 1):
        if k:
            driver = checkpoints[-1]
            data_dir = out / f"round{k}"
            ccfg = CollectConfig(suite=cfg.suite, frames=cfg.rounds[k - 1], seed=k, shard_frames=cfg.shard_frames, driver=str(driver))
            log(f"round {k}: {driver.name} from r{k - 1} drives {cfg.rounds[k - 1]} frames of {cfg.suite} -> {data_dir}")
            got = collect(ccfg, data_dir, executor=executor, workers=workers, address=address, progress=progress,
                          command=shlex.join(["robustdrive", "collect", "--suite", cfg.suite, "--frames", str(cfg.rounds[k - 1]),
                                              "--seed", str(k), "--shard-frames", str(cfg.shard_frames), "--driver", str(driver),
                                              "--out", str(data_dir)]))
            if got.failed:
                raise RuntimeError(f"round {k}: {len(got.failed)} episodes crashed while collecting into {data_dir}; "
                                   f"the first: {got.failed[0].error.strip().splitlines()[-1]}")
            st = got.manifest["stats"]
            if "standing_share" in st:
                log(f"round {k}: r{k - 1} stood in {100 * st['standing_share']:.0f} % of its frames, mean speed {st['mean_speed_mps']:.2f} m/s")
            rounds.append(data_dir)
        if cfg.model == "wor":
            checkpoints.append(_train_wor(cfg, epochs, out / f"r{k}", rounds, progress, log))
            continue
        tcfg = TrainConfig(model=cfg.model, data=cfg.data, extra_data=tuple(map(str, rounds)), epochs=epochs,
                           batch=cfg.batch, lr=cfg.lr, seed=cfg.seed, out=str(out / f"r{k}"), val_fraction=cfg.val_fraction,
                           threads=cfg.threads)
        log(f"r{k}: train {cfg.model} on {cfg.data}" + "".join(f" + {r.name}" for r in rounds) + f" -> {tcfg.out}")
        command = shlex.join(["robustdrive", "train", "--model", cfg.model, "--data", cfg.data, *map(str, rounds), "--epochs", str(tcfg.epochs),
                            "--batch", str(cfg.batch), "--lr", str(cfg.lr), "--out", tcfg.out, "--seed", str(cfg.seed),
                            "--val-fraction", str(cfg.val_fraction), "--threads", str(cfg.threads)])
        res = train(tcfg, progress=progress, command=command)
        _calibrate(res.weights, log)
        checkpoints.append(res.weights)
    return DaggerResult(checkpoints, rounds)


def _calibrate(weights: Path, log: Callable[[str], None]) -> None:
    """Choose the decode thresholds of a model that drives by them (its controller has a
    ``peak_p``: the interfuser family) on its held-out routes, once: a card that has them keeps
    them; other models are left as trained."""
    from robustdrive.models.zoo import read_card
    from robustdrive.training.calibrate import calibrate_density_threshold

    card = read_card(weights.stem, weights.parent) or {}
    if "calibration" in card or "peak_p" not in card.get("config", {}).get("controller", {}):
        return
    _points, best = calibrate_density_threshold(weights.stem, write=True, zoo_dir=weights.parent)
    log(f"{weights.parent.name}: decode thresholds peak_p {best.peak_p}, local_p {best.local_p} (F1 {best.f1:.3f} on the held-out routes)")


def _train_wor(cfg: DaggerConfig, epochs: int, out: Path, rounds: list[Path], progress: bool, log: Callable[[str], None]) -> Path:
    """One of wor's trainings: WOR's recipe on the data and the rounds so far; its weights."""
    from robustdrive.training.rails import WORTrainConfig, train_wor

    labels = Path(cfg.out) / "wor_q"  # round 0's values stay with the schedule, not in the expert's data directory
    wcfg = WORTrainConfig(data=cfg.data, out=str(out), labels=str(labels), extra_data=tuple(map(str, rounds)), epochs=epochs, batch=cfg.batch,
                          lr=cfg.lr, seed=cfg.seed, threads=cfg.threads, **({"ego": cfg.wor_ego} if cfg.wor_ego is not None else {}))
    log(f"{out.name}: WOR's recipe on {cfg.data}" + "".join(f" + {r.name}" for r in rounds) + f" -> {out}")
    command = shlex.join(["python", "-m", "robustdrive.training.rails", "--data", cfg.data, "--labels", str(labels),
                          *(a for r in rounds for a in ("--extra", str(r))),
                          "--out", str(out), "--epochs", str(epochs), "--batch", str(cfg.batch), "--lr", str(cfg.lr),
                          "--seed", str(cfg.seed), "--threads", str(cfg.threads)])
    train_wor(wcfg, progress=progress, command=command)
    return out / "wor.safetensors"
