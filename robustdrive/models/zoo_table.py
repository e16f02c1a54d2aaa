"""The zoo at a glance: one row per registered model from its model card (``robustdrive zoo``,
``models/README.md``), and recording closed-loop results into a card."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from robustdrive.config import artifact_dirs
from robustdrive.models._registry import list_models
from robustdrive.models._zoo import SHARED_WEIGHTS, checkpoint_paths, read_card, require_own_checkpoint, write_card


def zoo_rows() -> list[dict[str, Any]]:
    """Parameters, training and validation figures, clean closed-loop scores and the zoo directory
    (``dir``: where its card was found, first match of :func:`~robustdrive.config.artifact_dirs`) per model."""
    rows = []
    for name in list_models():
        card = None if name == "expert" else read_card(name)
        row: dict[str, Any] = {"model": name, "trained": card is not None or name == "expert"}
        if card:
            row["dir"] = checkpoint_paths(name)[1].parent
            val = card.get("validation") or {}
            train = card.get("training") or {}
            row.update({"params_m": card.get("parameters", 0) / 1e6, "epochs": train.get("epochs"), "train_min": (train.get("time_s") or 0) / 60,
                        "frames": (card.get("data") or {}).get("frames"), "ade_m": val.get("ade_m"), "fde_m": val.get("fde_m")})
            row["closed_loop"] = None if name in SHARED_WEIGHTS else card.get("closed_loop")  # the owner's, not its own
        rows.append(row)
    return rows


def format_zoo(rows: list[dict[str, Any]], markdown: bool = False) -> str:
    """The rows as an aligned text table or a Markdown table. When the checkpoints come from more
    than one zoo directory (a ``--home`` beside the shipped zoo), a last column numbers each row's
    directory in the order they are searched (1 first, as :func:`zoo_sources` lists them)."""
    head = ["model", "params (M)", "epochs", "train (min)", "frames", "val ADE (m)", "val FDE (m)", "clean DS", "RC", "IS", "suite x reps"]
    sources = zoo_sources(rows)

    def cells(r: dict[str, Any]) -> list[str]:
        if r["model"] == "expert":
            return ["expert", "-", "-", "-", "-", "-", "-", "privileged", "", "", ""]
        if not r["trained"]:
            return [r["model"], "not trained", "", "", "", "", "", "", "", "", ""]
        cl = r.get("closed_loop") or {}
        f = lambda v, fmt: (fmt % v) if isinstance(v, (int, float)) else "-"  # noqa: E731

        def pm(metric: str, fmt: str) -> str:  # mean ± std over repetitions (no std for one)
            std = cl.get(f"{metric}_std")
            return f(cl.get(metric), fmt) + (f" ± {fmt % std}" if isinstance(std, (int, float)) and math.isfinite(std) else "")

        return [r["model"], f(r["params_m"], "%.2f"), f(r["epochs"], "%d"), f(r["train_min"], "%.1f"), f(r["frames"], "%d"),
                f(r["ade_m"], "%.2f"), f(r["fde_m"], "%.2f"), pm("DS", "%.1f"), pm("RC", "%.1f"), pm("IS", "%.3f"),
                f"{cl['suite']} x {cl['reps']}" if cl else "-"]

    table = [cells(r) for r in rows]
    if len(sources) > 1:
        head.append("from")
        table = [[*c, str(sources.index(r["dir"]) + 1) if "dir" in r else ""] for c, r in zip(table, rows)]
    if markdown:
        return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(c) + " |" for c in table])
    widths = [max(len(x) for x in col) for col in zip(head, *table)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in [head, *table])


def zoo_sources(rows: list[dict[str, Any]]) -> list[Path]:
    """The zoo directories the rows' checkpoints come from, in the order they are searched."""
    used = {r["dir"] for r in rows if "dir" in r}
    return [d for d in artifact_dirs("models") if d in used]


def record_closed_loop(name: str, summary_row: dict[str, Any], command: str) -> None:
    """Write a clean closed-loop result (one row of ``summary.csv``) into the model's card."""
    require_own_checkpoint(name, "record a result into the card of")
    _, card_path = checkpoint_paths(name)
    card = json.loads(card_path.read_text())
    keys = ("DS", "DS_std", "RC", "RC_std", "IS", "IS_std", "suite", "reps", "episodes", "failed", "km_driven")
    card["closed_loop"] = {k: summary_row[k] for k in keys} | {
        "infractions": {k: summary_row[k] for k in summary_row if k.endswith("_per_km") or k in _COUNT_KEYS}, "command": command}
    write_card(card_path, card)


_COUNT_KEYS = ("collisions_pedestrian", "collisions_vehicle", "collisions_layout", "red_light", "stop_infraction",
               "outside_route_lanes", "route_dev", "route_timeout", "vehicle_blocked")
