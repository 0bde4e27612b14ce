"""What a sweep's command line names: its seeds (``0-4``) and its methods, each with its own
overrides (``ace-d:aw_mode=one_plus``), and the label (the runs' folder) each gets."""

from __future__ import annotations

import re
from typing import Any

from ace_torchrl.experiments.config import EVAL_SEED_OFFSET, MAX_SEED, ConfigError
from ace_torchrl.experiments.overrides import parse_overrides

__all__ = ["MAX_LABEL", "MAX_SEEDS", "parse_methods", "parse_seeds"]

#: the most seeds one sweep names (each is a run per method)
MAX_SEEDS = 10_000


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> ``[0, 1, 2, 3, 4]``; ``"0,3,7"`` and mixes like ``"0-2,5"`` work too.

    Examples:
        >>> parse_seeds("0-2,5")
        [0, 1, 2, 5]
    """
    seeds: list[int] = []
    if not isinstance(text, str) or not text.strip():
        raise ConfigError(f"seeds must look like '0-4' or '0,2,5', got {text!r}")
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not m:
            raise ConfigError(f"seeds: {part!r} is not a seed or a range (use '0-4' or '0,2,5')")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi > MAX_SEED:  # before the range is expanded: 0-4294967295 would fill the memory
            raise ConfigError(f"seeds: {part.strip()!r} goes past the largest seed, {MAX_SEED}")
        if hi < lo:
            raise ConfigError(
                f"seeds: the range {part.strip()!r} is empty (its end is below its start)"
            )
        if len(seeds) + hi - lo + 1 > MAX_SEEDS:  # before it is expanded (and each seed's
            raise ConfigError(  # config built and validated)
                f"seeds: {text.strip()!r} names more than {MAX_SEEDS} seeds"
            )
        seeds.extend(range(lo, hi + 1))
    named = set(seeds)
    if len(named) != len(seeds):
        raise ConfigError(f"seeds: {text!r} lists a seed twice")
    clash = next((s for s in seeds if s + EVAL_SEED_OFFSET in named), None)
    if clash is not None:  # mpe2 draws both runs' worlds from the same seed then
        raise ConfigError(
            f"seeds: {clash} and {clash + EVAL_SEED_OFFSET} both named: seed {clash}'s "
            f"evaluation env is seeded {clash} + {EVAL_SEED_OFFSET}, seed "
            f"{clash + EVAL_SEED_OFFSET}'s training env, so one run would be evaluated on the "
            "other's training worlds; leave one of them out"
        )
    return seeds


_NAME_LIKE = re.compile(r"[a-z][a-z0-9_-]*(:|$)")
#: what a label (a run's folder name) keeps of a value; any other character becomes ``_``, so
#: that no value (``wandb_group=../x``, ``env_options={...}``) puts a run outside its tree
_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]+")
#: a label's longest form: a folder name has at most 255 bytes on the usual file systems
MAX_LABEL = 120


def _label_part(value: Any) -> str:
    if isinstance(value, tuple):
        text = "x".join(map(str, value))
    elif isinstance(value, dict):
        text = "_".join(f"{k}_{_label_part(v)}" for k, v in value.items())
    else:
        text = str(value)
    return _UNSAFE.sub("_", text).strip("_") or "_"


def parse_methods(text: str) -> list[tuple[str, str, dict[str, Any]]]:
    """``"ma-d,ace-d:aw_mode=one_plus"`` -> ``[(label, method, overrides), ...]``.

    A method's overrides are separated by ``;``; a value may hold commas
    (``ace-d:num_cells=32,32``), and a tuple's label part joins it with ``x``. Two
    different runs whose values would give one label (``batch_size=256``, ``num_envs=256``)
    are labelled by ``key_value`` instead; the same run named twice, in any order of its
    overrides, is refused.

    Examples:
        >>> parse_methods("ma-d,ace-d:aw_mode=one_plus")
        [('ma-d', 'ma-d', {}), ('ace-d-one_plus', 'ace-d', {'aw_mode': 'one_plus'})]
        >>> parse_methods("ace-d:num_cells=32,32;aw_mode=robust,ma-d")[0]
        ('ace-d-32x32-robust', 'ace-d', {'num_cells': (32, 32), 'aw_mode': 'robust'})
    """
    from ace_torchrl.experiments.methods import METHODS

    out = []
    if not isinstance(text, str) or not text.strip():
        raise ConfigError("methods must be a comma-separated list, e.g. 'ma-s,ma-d,ace-d'")
    specs: list[str] = []
    for piece in text.split(","):
        # a piece that cannot be a method's name continues the previous one's override
        # value (num_cells=32,32): only a name-like piece ('ma-q') starts another method
        if specs and ":" in specs[-1] and not _NAME_LIKE.match(piece.strip()):
            specs[-1] += "," + piece
        else:
            specs.append(piece)
    for spec in specs:
        name, _, rest = spec.strip().partition(":")
        if name not in METHODS:
            raise ConfigError(f"methods: {name!r} is not a method; known: {sorted(METHODS)}")
        overrides = parse_overrides(rest.split(";")) if rest else {}
        label = "-".join([name, *(_label_part(v) for v in overrides.values())])
        out.append((label, name, overrides))
    runs = [(name, sorted(overrides.items(), key=lambda kv: kv[0])) for _, name, overrides in out]
    if any(run in runs[:i] for i, run in enumerate(runs)):
        raise ConfigError(f"methods: {text!r} names the same run twice")
    labels = [label for label, _, _ in out]
    for i, (label, name, overrides) in enumerate(out):
        if labels.count(label) > 1:  # different runs, one label: name the keys too
            parts = (f"{k}_{_label_part(v)}" for k, v in overrides.items())
            out[i] = ("-".join([name, *parts]), name, overrides)
    labels = [label for label, _, _ in out]
    shared = sorted({label for label in labels if labels.count(label) > 1})
    if shared:  # a key_value label that another run's value spells out
        raise ConfigError(f"methods: {text!r} gives two runs the label(s) {shared}")
    for label, _, _ in out:
        if len(label) > MAX_LABEL:
            raise ConfigError(
                f"methods: the label {label[:40]!r}... is {len(label)} characters, over "
                f"{MAX_LABEL} (it names the runs' folder): sweep with shorter override values"
            )
    return out
