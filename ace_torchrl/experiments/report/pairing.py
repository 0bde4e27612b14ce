"""Is seed s really the same run up to the change for every method? Checked on the data.

The paired comparisons assume that every method's seed s plays the same run until the first
change. That holds by construction for methods that train alike until then (the same
sampler family, with or without Adaptive Weighting, which acts only from a change on, and
triggered by the schedule), on one
platform, when no resume drew other episodes. :func:`pairing` checks it on what the runs
recorded: for each seed and each group of methods that train alike before the first change,
the training returns and the evaluation curve up to that change must be identical. A run
that left its group's reference earlier is listed with the episode where it did; the report
flags it (and counts it: seeds are never dropped).
"""

from __future__ import annotations

import json
from collections import defaultdict
from typing import Any

import numpy as np

from ace_torchrl.experiments.methods import get_method
from ace_torchrl.experiments.report.runs import RunRecord

__all__ = ["pairing", "prefix_group"]

# config fields that act only at or after a change, or not on training at all
_NOT_BEFORE_THE_CHANGE = frozenset(
    {
        "method",
        "seed",
        "run_dir",
        "progress",
        "logger",
        "wandb_group",
        "wandb_project",
        "keep_checkpoints",
        "checkpoint_every",
        "resolved_schedule",
        "resolved_settings",  # the method's own options: AW's, ES's window (PER: its family)
        "schema",
        "es_min_window",
    }
)


def prefix_group(config: dict[str, Any]) -> str | None:
    """A key shared by the configs that train alike until the first change, or ``None``
    (an unknown method, or a change detector's, which may act at any time)."""
    try:
        method = get_method(config.get("method"))
    except ValueError:
        return None
    if method.trigger != "schedule":
        return None
    # AW acts from a change on (AdaptiveWeightingLoss is exactly the wrapped loss until
    # on_change(), its redraws on a stream of their own), so its settings act only after it
    ignore = set(_NOT_BEFORE_THE_CHANGE) | {k for k in config if k.startswith("aw_")}
    if method.sampler != "per":
        ignore |= {k for k in config if k.startswith("per_")}
    kept = {k: v for k, v in config.items() if k not in ignore}
    family = "per" if method.sampler == "per" else "uniform"  # screening starts at a change
    return json.dumps([family, kept], sort_keys=True, default=str)


def _prefix(record: RunRecord, until: int) -> dict[str, np.ndarray]:
    out = {}
    for name, curves in (("train", record.train), ("eval", record.eval)):
        keep = curves["episodes"] <= until
        for key in ("episodes", "hunters", "prey"):
            out[f"{name}_{key}"] = curves[key][keep]
    return out


def _first_difference(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> int | None:
    """The first episode where two prefixes differ (``None``: identical)."""
    found = []
    for name in ("train", "eval"):
        ea, eb = a[f"{name}_episodes"], b[f"{name}_episodes"]
        n = min(len(ea), len(eb))
        if len(ea) != len(eb):  # one recorded a row the other did not
            found.append(int((ea if len(ea) > n else eb)[n]))
        mismatch = np.flatnonzero(ea[:n] != eb[:n])
        if mismatch.size:
            found.append(int(min(ea[mismatch[0]], eb[mismatch[0]])))
            continue
        for key in ("hunters", "prey"):
            va, vb = a[f"{name}_{key}"][:n], b[f"{name}_{key}"][:n]
            differs = ~((va == vb) | (np.isnan(va) & np.isnan(vb)))
            if differs.any():
                found.append(int(ea[:n][differs.argmax()]))
    return min(found) if found else None


def pairing(records: list[RunRecord]) -> dict[str, Any]:
    """For every seed, the runs that should be the same run up to the first change, checked.

    Returns ``{"groups": [[labels that train alike], ...], "pairs": n checked,
    "unpaired": [{"run", "against", "seed", "episode", "change"}, ...]}``: each run is
    compared with its group's reference for that seed (the run that most of the others are
    identical to; ``ma-d`` first among equals), on the training returns and the evaluation
    curve at every episode up to the first change.
    """
    by_group: dict[str, dict[int, list[RunRecord]]] = defaultdict(lambda: defaultdict(list))
    labels: dict[str, set[str]] = defaultdict(set)
    for r in records:
        key = prefix_group(r.config) if r.usable and r.changes else None
        if key is not None and r.seed is not None:
            by_group[key][r.seed].append(r)
            labels[key].add(r.label)
    pairs, unpaired = 0, []
    for seeds in by_group.values():
        for seed, runs in sorted(seeds.items()):
            runs = sorted(runs, key=lambda r: (r.label != "ma-d", r.label))
            until = min(r.changes[0] for r in runs)
            prefixes = [_prefix(r, until) for r in runs]
            # the reference: the run most others agree with (ma-d first among equals), so
            # that one odd run is named, not every run that agrees with the rest
            agree = [sum(_first_difference(p, q) is None for q in prefixes) for p in prefixes]
            ref = agree.index(max(agree))
            for i, other in enumerate(runs):
                if i == ref:
                    continue
                pairs += 1
                episode = _first_difference(prefixes[ref], prefixes[i])
                if episode is not None:
                    unpaired.append(
                        {
                            "run": f"{other.label}/seed{seed}",
                            "against": f"{runs[ref].label}/seed{seed}",
                            "seed": seed,
                            "episode": episode,
                            "change": until,
                        }
                    )
    groups = sorted(sorted(v) for v in labels.values() if len(v) > 1)
    return {"groups": groups, "pairs": pairs, "unpaired": unpaired}
