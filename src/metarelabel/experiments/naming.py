"""How experiments are named and compared: the config keys that never define an experiment, the dotted keys in which
two configs differ, and config values written as labels and directory names.

Shared by :mod:`metarelabel.experiments.sweep` (point directories and labels, the resume check) and
:mod:`metarelabel.experiments.report` (grouping runs and labelling groups), so that neither imports the other.
"""

from __future__ import annotations

import glob
import json
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from metarelabel.config import flatten_dict

__all__ = [
    "MISSING",
    "NON_EXPERIMENT_KEYS",
    "budget_root",
    "canon",
    "config_differences",
    "dir_token",
    "format_value",
    "short_keys",
]

NON_EXPERIMENT_KEYS: tuple[str, ...] = (
    "progress_bar",
    "tensorboard",
    "wandb",
    "num_threads",
    "device",
    "checkpoint_every",
    "checkpoint_buffers",
)
"""Config keys that never define an experiment (how a run is displayed, logged, placed or checkpointed, not what it
computes): runs that differ only in these (and ``seed``) are seeds of one experiment."""

MISSING = "<missing>"
"""Stands for a key that a (flattened) config does not have, when configs are compared."""


def canon(v: Any) -> str:
    """A canonical JSON string of a config value, for comparing and hashing values."""
    return json.dumps(v, sort_keys=True, default=str)


def config_differences(a: Mapping[str, Any], b: Mapping[str, Any], ignore: Iterable[str] = ()) -> list[str]:
    """Dotted keys in which two (nested) config dicts differ, ignoring the given top-level or dotted keys."""
    fa, fb = flatten_dict(a), flatten_dict(b)
    skip = set(ignore)
    keys = sorted(set(fa) | set(fb))
    return [k for k in keys if k not in skip and canon(fa.get(k, MISSING)) != canon(fb.get(k, MISSING))]


def short_keys(keys: Sequence[str]) -> dict[str, str]:
    """Shortest unambiguous names: the last dotted component where unique among ``keys``, else the full key."""
    last = [k.rsplit(".", 1)[-1] for k in keys]
    return {k: (s if last.count(s) == 1 else k) for k, s in zip(keys, last, strict=True)}


def format_value(v: Any) -> str:
    """A config value as a person writes it: ``0.1``, ``1e-05``, ``true``, ``16-16`` for a tuple."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if v is None:
        return "none"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "-".join(format_value(x) for x in v) if v else "empty"
    if isinstance(v, Mapping):
        return "+".join(f"{k}-{format_value(x)}" for k, x in sorted(v.items())) if v else "empty"
    return str(v)


def dir_token(v: Any) -> str:
    """:func:`format_value` made safe as (part of) a directory name."""
    return re.sub(r"[^A-Za-z0-9._+\-]", "_", format_value(v))


def budget_root(base: Path, iters: int | None) -> Path:
    """The sweep root of ``base`` run at ``iters`` iterations, ``base-it<iters>`` (``base`` itself for the preset's
    own budget, ``iters=None``), as the reproduction scripts name them.

    If that root was not run, the largest budget of ``base`` that was: ``base`` (the preset's budget, of which the
    others are reductions) before every ``base-it<N>``, and those by the number ``N``, not by the name (``-it12``
    after ``-it5``); if none was, the asked path, which does not exist.
    """
    want = base if iters is None else base.with_name(f"{base.name}-it{iters}")
    if want.is_dir():
        return want
    if base.is_dir():
        return base
    found = []
    for p in base.parent.glob(f"{glob.escape(base.name)}-it*"):
        m = re.fullmatch(rf"{re.escape(base.name)}-it(\d+)", p.name)
        if m and p.is_dir():
            found.append((int(m.group(1)), p))
    return max(found)[1] if found else want
