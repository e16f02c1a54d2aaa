"""Episode specs and episode results (DESIGN §2, §8); their hashes come from :mod:`robustdrive.config`.

An episode is a pure function of its :class:`EpisodeSpec`; the spec carries everything that decides
its outcome, including the seed its random streams derive from, so the same spec gives the same
:class:`EpisodeResult` on any executor and in any process.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robustdrive.config import from_dict, to_jsonable

EPISODE_STATUSES = ("ok", "failed")


def _route_digest(route_id: str) -> int:
    """A stable 64-bit integer digest of a route id (Python's ``hash()`` is salted per process)."""
    return int.from_bytes(hashlib.sha256(route_id.encode("utf-8")).digest()[:8], "big")


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything that determines one closed-loop episode; the unit of work of the harness."""

    model: str  # registry name of the policy, e.g. "pcsg"
    attack: str  # attack name, "clean" for none; its kwargs go in ``params``
    suite: str  # route suite, e.g. "long"
    route_id: str  # route id inside the suite
    repetition: int  # repetition index, 0-based
    seed: int  # base seed of the run, >= 0
    config_hash: str  # hash of the run config that produced this spec
    params: dict[str, Any] = field(default_factory=dict, hash=False)  # JSON-able extra knobs

    def __post_init__(self) -> None:
        for name in ("model", "attack", "suite", "route_id", "config_hash"):
            if not isinstance(getattr(self, name), str):
                raise TypeError(f"EpisodeSpec.{name} must be a str, got {getattr(self, name)!r}")
        for name in ("repetition", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"EpisodeSpec.{name} must be a non-negative int, got {value!r}")
            object.__setattr__(self, name, int(value))
        if not isinstance(self.params, Mapping):
            raise TypeError(f"EpisodeSpec.params must be a dict, got {type(self.params).__name__}")
        object.__setattr__(self, "params", to_jsonable(dict(self.params)))

    @property
    def episode_id(self) -> str:
        """Unique id of the episode within a run; the resume key."""
        return f"{self.model}/{self.attack}/{self.suite}/{self.route_id}/rep{self.repetition}"

    @property
    def task_id(self) -> str:
        """Its name to the executors (:mod:`robustdrive.parallel`): the episode id."""
        return self.episode_id

    def failed(self, reason: str, timings: Mapping[str, Any] | None = None) -> EpisodeResult:
        """This episode's result when it could not run (an executor records ``reason``, a traceback)."""
        return EpisodeResult.failed(self, reason, timings)

    @property
    def seed_sequence(self) -> np.random.SeedSequence:
        """Root of the episode's random streams, from (seed, repetition, route id).

        Model and attack are deliberately left out: every model and attack meets the same traffic
        on a given route and repetition, so their scores are paired comparisons. Use
        ``seed_sequence.spawn(n)`` for independent child streams (traffic, sensors, attack).
        """
        return np.random.SeedSequence([self.seed, self.repetition, _route_digest(self.route_id)])

    @property
    def rng_seed(self) -> int:
        """A 63-bit integer seed for ``env.reset(seed=...)``, ``np.random.default_rng`` or torch."""
        return int(self.seed_sequence.generate_state(1, dtype=np.uint64)[0]) & (2**63 - 1)

    @property
    def attack_seed(self) -> int:
        """The seed of the attack's own random stream (random starts, noise): a child of
        :attr:`seed_sequence` that leaves the simulator's streams untouched."""
        child = np.random.SeedSequence(self.seed_sequence.entropy, spawn_key=(1,))
        return int(child.generate_state(1, dtype=np.uint64)[0]) & (2**63 - 1)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict of the fields."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EpisodeSpec:
        """Inverse of :meth:`to_dict`; unknown keys are rejected so that format drift is noticed."""
        return from_dict(cls, data)


@dataclass(frozen=True)
class EpisodeResult:
    """The outcome of one episode, as stored one line per episode in ``episodes.jsonl``."""

    spec: EpisodeSpec
    status: str  # "ok" or "failed"
    record: dict[str, Any] | None  # scoring.RouteRecord as a dict (opaque to the harness)
    scores: dict[str, Any] | None  # driving_score, route_completion, infraction_penalty, ...
    events: list[dict[str, Any]] = field(default_factory=list)  # infractions with frame, position
    attack_stats: dict[str, Any] = field(default_factory=dict)  # e.g. mean perturbation, steps
    timings: dict[str, Any] = field(default_factory=dict)  # seconds, e.g. {"wall_s": 12.3}
    error: str = ""  # traceback when status == "failed"
    host: dict[str, Any] = field(default_factory=dict)  # the machine that drove it (bench.host.host_info)

    def __post_init__(self) -> None:
        if not isinstance(self.spec, EpisodeSpec):
            raise TypeError(f"EpisodeResult.spec must be an EpisodeSpec, got {type(self.spec).__name__}")
        if self.status not in EPISODE_STATUSES:
            raise ValueError(f"EpisodeResult.status must be one of {EPISODE_STATUSES}, got {self.status!r}")

    @property
    def episode_id(self) -> str:
        """The spec's episode id."""
        return self.spec.episode_id

    @property
    def task_id(self) -> str:
        """The id of its task to the executors (:mod:`robustdrive.parallel`): the episode id."""
        return self.spec.episode_id

    @property
    def ok(self) -> bool:
        """True when the episode ran to its end."""
        return self.status == "ok"

    @classmethod
    def failed(cls, spec: EpisodeSpec, error_text: str, timings: Mapping[str, Any] | None = None) -> EpisodeResult:
        """A result for an episode that crashed; ``error_text`` is its traceback or reason."""
        return cls(
            spec=spec,
            status="failed",
            record=None,
            scores=None,
            events=[],
            attack_stats={},
            timings=dict(timings or {}),
            error=error_text,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict; ``episode_id`` is included for readers of the file (ignored on load)."""
        return {
            "episode_id": self.episode_id,
            "spec": self.spec.to_dict(),
            "status": self.status,
            "record": self.record,
            "scores": self.scores,
            "events": self.events,
            "attack_stats": self.attack_stats,
            "timings": self.timings,
            "error": self.error,
            "host": self.host,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EpisodeResult:
        """Inverse of :meth:`to_dict`."""
        spec = EpisodeSpec.from_dict(data["spec"])
        if "episode_id" in data and data["episode_id"] != spec.episode_id:
            raise ValueError(f"episode_id {data['episode_id']!r} does not match its spec ({spec.episode_id!r})")
        return cls(
            spec=spec,
            status=data["status"],
            record=data.get("record"),
            scores=data.get("scores"),
            events=list(data.get("events") or []),
            attack_stats=dict(data.get("attack_stats") or {}),
            timings=dict(data.get("timings") or {}),
            error=data.get("error", ""),
            host=dict(data.get("host") or {}),
        )
