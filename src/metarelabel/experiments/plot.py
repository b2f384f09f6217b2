"""Learning-curve plots with bootstrap confidence bands over seeds (rliable: :func:`.stats.curve_band`).

Uses matplotlib's object-oriented API (``Figure`` + ``FigureCanvasAgg``) so pyplot's global state and
the process-wide backend are left untouched.
"""

from __future__ import annotations

import io
import json
import textwrap
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from metarelabel.config import flatten_dict
from metarelabel.experiments.naming import MISSING, canon, format_value, short_keys
from metarelabel.experiments.stats import curve_band
from metarelabel.logger import PROGRESS_FILE, read_progress

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["distinguishing_labels", "plot_runs", "save_figure"]

LEGEND_WIDTH = 90
"""Legend labels are wrapped at this many characters (the legend spans the figure's width below the axes)."""
LEGEND_LINE_INCHES = 0.2
"""Height added to the figure per legend line (small font), so that the axes keep their size."""


def distinguishing_labels(configs: Sequence[Mapping[str, Any]]) -> list[str]:
    """``"key=value, ..."`` for each of several flattened configs, naming the fewest keys that tell them all apart.

    Keys are picked greedily, each time the one that separates the most configs (ties: alphabetical), until every
    config has its own label or no differing key is left; keys are shortened to their last component where that
    is unambiguous. Configs that differ at all get distinct labels, however many keys they differ in.
    """
    keys = sorted(set().union(*configs)) if configs else []
    differing = [k for k in keys if len({canon(c.get(k, MISSING)) for c in configs}) > 1]
    chosen: list[str] = []

    def n_distinct(ks: Sequence[str]) -> int:
        return len({tuple(canon(c.get(k, MISSING)) for k in ks) for c in configs})

    while n_distinct(chosen) < len(configs) and len(chosen) < len(differing):
        rest = [k for k in differing if k not in chosen]
        chosen.append(max(rest, key=lambda k: (n_distinct([*chosen, k]), -rest.index(k))))
    names = short_keys(chosen)
    return [", ".join(f"{names[k]}={format_value(c.get(k, MISSING))}" for k in chosen) for c in configs]


def save_figure(fig: Figure, path: Path, dpi: int = 150) -> None:
    """Render ``fig`` in memory, in the format its suffix names (png without one), and write it atomically
    (:func:`metarelabel.io.atomic_write_bytes`): a failed write (a full disk) leaves the previous file, or none, and
    never half an image.

    Raises:
        ValueError: the suffix names no format matplotlib writes.
        OSError: the write failed; nothing was left at ``path``.
    """
    from metarelabel.io import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".").lower() or None, dpi=dpi)
    atomic_write_bytes(path, buf.getvalue())


# ---------------------------------------------------------------------------------------------------- runs


def _load_config(run_dir: Path) -> dict[str, Any] | None:
    path = run_dir / "config.json"
    if not path.is_file():
        return None
    with open(path, encoding="utf-8") as f:
        cfg = json.load(f)
    return cfg if isinstance(cfg, dict) else {"_config": cfg}


def _drop_key_path(cfg: dict[str, Any], dotted: str) -> dict[str, Any]:
    """Returns a deep-ish copy of ``cfg`` without the (dot-separated) key path ``dotted``."""
    head, _, tail = dotted.partition(".")
    out = dict(cfg)
    if head in out:
        if tail:
            if isinstance(out[head], dict):
                out[head] = _drop_key_path(out[head], tail)
        else:
            del out[head]
    return out


def _default_label(run_dir: Path, cfg: dict[str, Any] | None) -> str:
    if cfg is not None:
        algo = cfg.get("algo")
        env = cfg.get("env")
        family = env.get("family") if isinstance(env, dict) else None
        if algo is not None and family is not None:
            return f"{algo} / {family}"
        if algo is not None:
            return str(algo)
    return run_dir.parent.name or run_dir.name


def _curve(data: dict[str, np.ndarray], x: str, y: str, run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """Extracts a sorted (x, y) curve with unique x (last value wins) and no nan."""
    for col in (x, y):
        if col not in data:
            raise ValueError(f"{run_dir / PROGRESS_FILE}: column {col!r} not found; available columns: {list(data)}")
        if data[col].dtype.kind != "f":
            raise ValueError(f"{run_dir / PROGRESS_FILE}: column {col!r} is not numeric")
    xs, ys = data[x], data[y]
    keep = ~(np.isnan(xs) | np.isnan(ys))
    xs, ys = xs[keep], ys[keep]
    if xs.size == 0:
        raise ValueError(f"{run_dir / PROGRESS_FILE}: no rows with both {x!r} and {y!r} set")
    order = np.argsort(xs, kind="stable")
    xs, ys = xs[order], ys[order]
    # Unique x, keeping the last occurrence (e.g. rows re-logged after a resume).
    last = np.r_[xs[1:] != xs[:-1], True]
    return xs[last], ys[last]


def plot_runs(
    run_dirs: Sequence[Path],
    out: Path,
    x: str = "Number of env steps total",
    y: str = "AverageReturn_all_test_tasks",
    label_by: Callable[[Path, dict[str, Any] | None], str] | None = None,
    title: str | None = None,
    rng_seed: int = 0,
    ignore_keys: Sequence[str] = ("seed",),
) -> Figure:
    """Plots mean learning curves with 95% bootstrap bands, one line per group of seeds.

    Runs are grouped by their ``config.json`` with the key paths in ``ignore_keys`` removed (default: the
    top-level ``"seed"``); runs without ``config.json`` are grouped by the name of their parent
    directory. Within a group every seed's curve is linearly interpolated onto the union of the seeds'
    x values, truncated to the smallest final x among them.

    Args:
        run_dirs: Run directories, each containing ``progress.csv`` (and optionally ``config.json``).
        out: Output image; the format follows the suffix (``.png``, ``.pdf``, ...). Parents are created.
        x: Column for the x axis.
        y: Column for the y axis.
        label_by: Optional ``f(run_dir, config_or_None) -> str`` giving a group's legend label (called on
            the group's first run). Default: ``"<algo> / <env.family>"`` from the config when available,
            else the parent directory name. Groups with equal default labels are told apart by the fewest
            config entries that distinguish them (:func:`distinguishing_labels`).
        title: Optional axes title.
        rng_seed: Seed for the bootstrap.
        ignore_keys: Dot-separated config key paths ignored when grouping.

    Returns:
        The figure (already saved). Its legend sits below the axes, labels wrapped at :data:`LEGEND_WIDTH`
        characters, and the figure is as much taller as the legend needs, so nothing is cut off.

    Raises:
        ValueError: If ``run_dirs`` is empty, a run has no ``progress.csv``, or ``x``/``y`` is missing or
            not numeric (the message lists the available columns).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    run_dirs = [Path(d) for d in run_dirs]
    if not run_dirs:
        raise ValueError("plot_runs needs at least one run directory")

    # --- load and group
    groups: dict[str, dict[str, Any]] = {}
    for run_dir in run_dirs:
        progress = run_dir / PROGRESS_FILE
        if not progress.is_file():
            raise ValueError(f"run directory {run_dir} has no {PROGRESS_FILE}")
        curve = _curve(read_progress(progress), x, y, run_dir)
        cfg = _load_config(run_dir)
        if cfg is not None:
            stripped = cfg
            for key_path in ignore_keys:
                stripped = _drop_key_path(stripped, key_path)
            gkey = "cfg:" + json.dumps(stripped, sort_keys=True, default=str)
        else:
            stripped = None
            gkey = "dir:" + str(run_dir.parent.resolve())
        group = groups.setdefault(gkey, {"runs": [], "curves": [], "cfg": stripped, "raw_cfg": cfg})
        group["runs"].append(run_dir)
        group["curves"].append(curve)

    # --- labels
    for g in groups.values():
        first = g["runs"][0]
        if label_by is not None:
            g["label"] = str(label_by(first, g["raw_cfg"]))
        else:
            g["label"] = _default_label(first, g["cfg"])
    if label_by is None:
        by_label: dict[str, list[dict[str, Any]]] = {}
        for g in groups.values():
            by_label.setdefault(g["label"], []).append(g)
        for label, clash in by_label.items():
            if len(clash) < 2:
                continue
            extras = distinguishing_labels([flatten_dict(g["cfg"]) if g["cfg"] is not None else {} for g in clash])
            for g, extra in zip(clash, extras, strict=True):
                g["label"] = f"{label} [{extra or g['runs'][0].parent}]"

    # --- draw: the legend goes below the axes, inside the figure, which grows by the legend's height
    ordered = sorted(groups.values(), key=lambda g: g["label"])
    labels = [textwrap.fill(f"{g['label']} (n={len(g['curves'])} seeds)", LEGEND_WIDTH) for g in ordered]
    legend_lines = sum(label.count("\n") + 1 for label in labels)
    fig = Figure(figsize=(7.0, 4.5 + LEGEND_LINE_INCHES * legend_lines), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for g, label in zip(ordered, labels, strict=True):
        curves: list[tuple[np.ndarray, np.ndarray]] = g["curves"]
        x_max = min(float(cx[-1]) for cx, _ in curves)
        grid = np.unique(np.concatenate([cx for cx, _ in curves]))
        grid = grid[grid <= x_max]
        ys = np.stack([np.interp(grid, cx, cy) for cx, cy in curves])  # (seeds, len(grid))
        mean, lo, hi = curve_band(ys, reps=2000, ci=0.95, seed=rng_seed)
        (line,) = ax.plot(grid, mean, label=label, marker="o" if grid.size == 1 else None)
        ax.fill_between(grid, lo, hi, alpha=0.25, color=line.get_color(), linewidth=0)
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    if title is not None:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    fig.legend(loc="outside lower center", fontsize="small", frameon=False)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, out)
    return fig
