"""Tables and learning curves of groups of runs: ``metarelabel report RUNS... -o OUTDIR``.

Runs are grouped by their ``config.json`` minus ``seed`` and minus :data:`NON_EXPERIMENT_KEYS`
(:mod:`metarelabel.experiments.naming`); each group is one experiment whose seeds are averaged. For each group the
report gives the final test return and success (from the run's ``eval.json``): the interquartile mean (IQM) and
the mean over seeds, each with a 95% stratified-bootstrap confidence interval computed by rliable
(:mod:`metarelabel.experiments.stats`), and the number of seeds, as ``report.md`` and ``report.csv``, plus one
learning-curve figure per metric with bootstrap bands (:func:`metarelabel.experiments.plot.plot_runs`) and, on
request, performance profiles (the fraction of seeds whose final score exceeds each threshold, with bands).

With ``group_by`` the caller names the config keys in which groups may differ; runs that differ in any other key
are refused (:class:`ReportError` listing the keys), so that a table never silently averages different experiments.
"""

from __future__ import annotations

import csv
import difflib
import io
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from metarelabel.config import flatten_dict
from metarelabel.experiments.naming import MISSING, NON_EXPERIMENT_KEYS, canon, format_value, short_keys
from metarelabel.experiments.stats import AGGREGATES, N_BOOT, aggregate_estimates, performance_profiles

__all__ = [
    "NON_EXPERIMENT_KEYS",
    "METRICS",
    "Group",
    "ReportError",
    "RunRecord",
    "find_runs",
    "group_runs",
    "load_record",
    "output_names",
    "write_report",
]

METRICS: tuple[tuple[str, str, str], ...] = (
    ("return", "AverageReturn_all_test_tasks", "test return"),
    ("success", "eval_test/success_last", "test success"),
)
"""``(short name, eval.json summary key = progress.csv column, title)`` of the reported metrics."""

CI_LEVEL = 0.95


class ReportError(ValueError):
    """The runs cannot be reported as asked; the message says why and which runs or keys are concerned."""


# --------------------------------------------------------------------------------------------------- config keys


def _sort_key(v: Any) -> tuple[int, float, str]:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return (0, float(v), "")
    return (1, 0.0, canon(v))


# --------------------------------------------------------------------------------------------------- runs


@dataclass(frozen=True)
class RunRecord:
    """One finished run, as the report sees it."""

    run_dir: Path
    config: dict[str, Any]
    """The flattened config minus ``seed`` and :data:`NON_EXPERIMENT_KEYS`."""
    raw_config: dict[str, Any]
    seed: Any
    final: dict[str, float]
    """Metric short name (``return``, ``success``) -> final value from ``eval.json``."""


def find_runs(paths: Iterable[Path | str]) -> list[Path]:
    """Run directories among ``paths``: each is a run dir (has ``config.json``) or is searched recursively for them.

    Raises:
        ReportError: a path does not exist or holds no run.
    """
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise ReportError(f"{p}: no such directory")
        if (p / "config.json").is_file():
            found.append(p)
            continue
        below = sorted(
            c.parent for c in p.rglob("config.json") if not any(x.startswith("_") for x in c.relative_to(p).parts)
        )
        if not below:
            raise ReportError(f"{p}: not a run directory (no config.json) and no run directories below it")
        found += below
    unique: dict[Path, Path] = {}
    for p in found:
        unique.setdefault(p.resolve(), p)
    return list(unique.values())


def load_record(run_dir: Path) -> RunRecord:
    """Read a run's ``config.json``, ``progress.csv`` (must exist) and ``eval.json``.

    Raises:
        ReportError: a file is missing or unreadable, or ``eval.json`` lacks a reported metric.
    """
    for name in ("config.json", "progress.csv", "eval.json"):
        if not (run_dir / name).is_file():
            hint = " (the run is not finished; resume it or leave it out)" if name == "eval.json" else ""
            raise ReportError(f"{run_dir}: no {name}{hint}")
    try:
        raw = json.loads((run_dir / "config.json").read_text())
        ev = json.loads((run_dir / "eval.json").read_text())
    except (OSError, ValueError, RecursionError) as e:  # ValueError: JSON syntax or encoding
        raise ReportError(f"{run_dir}: unreadable config.json or eval.json ({type(e).__name__}: {e})") from e
    if not isinstance(raw, dict) or not isinstance(ev, dict) or not isinstance(ev.get("summary"), dict):
        raise ReportError(f"{run_dir}: config.json or eval.json is not a metarelabel run's")
    final: dict[str, float] = {}
    for short, key, _ in METRICS:
        if key not in ev["summary"]:
            raise ReportError(f"{run_dir}/eval.json: summary has no {key!r}")
        final[short] = float(ev["summary"][key])
    flat = flatten_dict(raw)
    cfg = {k: v for k, v in flat.items() if k != "seed" and k.split(".", 1)[0] not in NON_EXPERIMENT_KEYS}
    return RunRecord(run_dir, cfg, raw, raw.get("seed"), final)


@dataclass
class Group:
    """The seeds of one experiment."""

    label: str
    values: dict[str, Any]
    """The grouping keys' values (keys that differ between groups, or those named by ``group_by``)."""
    runs: list[RunRecord] = field(default_factory=list)
    stats: dict[str, dict[str, tuple[float, float, float]]] = field(default_factory=dict)
    """Metric short name -> aggregate (``iqm``, ``mean``) -> ``(point, ci_low, ci_high)`` over the seeds."""

    @property
    def seeds(self) -> list[Any]:
        return [r.seed for r in self.runs]


def _resolve_group_by(names: Sequence[str], keys: Sequence[str]) -> list[str]:
    """``--group-by`` names -> dotted keys: an exact key, a section (``agent`` = all ``agent.*``) or a unique last
    component (``kl_lambda`` = ``agent.kl_lambda``)."""
    out: list[str] = []
    for name in names:
        if name == "seed":
            raise ReportError("--group-by seed: the seed is what a group averages over")
        if name in NON_EXPERIMENT_KEYS:
            raise ReportError(
                f"--group-by {name}: does not define an experiment (ignored: {', '.join(NON_EXPERIMENT_KEYS)})"
            )
        if name in keys:
            matched = [name]
        else:
            matched = [k for k in keys if k.startswith(name + ".")] or [k for k in keys if k.endswith("." + name)]
            if len(matched) > 1 and not all(k.startswith(name + ".") for k in matched):
                raise ReportError(f"--group-by {name} is ambiguous: {', '.join(matched)}; give the dotted key")
        if not matched:
            by_last = {k.rsplit(".", 1)[-1]: k for k in keys}
            close = difflib.get_close_matches(name, keys, n=1) or [
                by_last[m] for m in difflib.get_close_matches(name, list(by_last), n=1, cutoff=0.5)
            ]
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ReportError(f"--group-by {name}: no such config key in the runs{hint}")
        out += [k for k in matched if k not in out]
    return out


def _values_preview(records: Sequence[RunRecord], key: str, limit: int = 4) -> str:
    vals: dict[str, Any] = {}
    for r in records:
        v = r.config.get(key, MISSING)
        vals.setdefault(canon(v), v)
    items = sorted(vals.values(), key=_sort_key)
    shown = ", ".join(format_value(v) for v in items[:limit])
    return shown + (", ..." if len(items) > limit else "")


def group_runs(records: Sequence[RunRecord], group_by: Sequence[str] | None = None) -> tuple[list[Group], list[str]]:
    """Group runs into experiments.

    Args:
        records: the runs.
        group_by: config keys (see :func:`_resolve_group_by` for the accepted forms) in which groups may differ;
            None = group by the full config minus ``seed`` and :data:`NON_EXPERIMENT_KEYS`.

    Returns:
        ``(groups, label_keys)``: the groups sorted by their values, and the keys that differ between groups
        (those that name them).

    Raises:
        ReportError: no runs; runs of one group (same values of the ``group_by`` keys) differ in a key not named;
            two runs of a group share a seed.
    """
    if not records:
        raise ReportError("no runs to report")
    all_keys = sorted(set().union(*(r.config for r in records)))
    differing = [k for k in all_keys if len({canon(r.config.get(k, MISSING)) for r in records}) > 1]
    if group_by is None:
        keys = differing
    else:
        keys = _resolve_group_by(group_by, all_keys)
        # a key the named keys determine (e.g. a method's own setting, present in its runs only, when grouping by
        # algorithm) splits no group: only keys that differ inside a group of the named keys must be named
        seen: dict[tuple[str, str], str] = {}  # (unnamed key, group) -> the key's value in that group
        unnamed: list[str] = []
        for r in records:
            g = canon([r.config.get(k, MISSING) for k in keys])
            for k in differing:
                v = canon(r.config.get(k, MISSING))
                if k not in keys and k not in unnamed and seen.setdefault((k, g), v) != v:
                    unnamed.append(k)
        unnamed.sort()
        if unnamed:
            detail = "; ".join(f"{k} ({_values_preview(records, k)})" for k in unnamed)
            raise ReportError(
                f"runs with the same --group-by values still differ in keys it does not name: {detail}. Add them "
                "to --group-by or report those runs separately"
            )
    label_keys = [k for k in keys if k in differing]
    naming = _naming_keys(records, label_keys)
    by_values: dict[str, Group] = {}
    names = short_keys(naming)
    for r in records:
        values = {k: r.config.get(k, MISSING) for k in keys}
        gkey = canon([values[k] for k in keys])
        if gkey not in by_values:
            # a key a group's runs do not set is left out of its label (the set of named values still tells the
            # groups apart)
            shown = [k for k in naming if values[k] is not MISSING]
            label = ", ".join(f"{names[k]}={format_value(values[k])}" for k in shown) or _default_label(r)
            by_values[gkey] = Group(label, values)
        by_values[gkey].runs.append(r)
    groups = sorted(by_values.values(), key=lambda g: [_sort_key(g.values[k]) for k in keys])
    for g in groups:
        seen: dict[str, Path] = {}
        for r in g.runs:
            s = canon(r.seed)
            if s in seen:
                raise ReportError(
                    f"{seen[s]} and {r.run_dir} are the same experiment with the same seed {r.seed}; "
                    "pass only one of them (a duplicate would count twice)"
                )
            seen[s] = r.run_dir
        g.runs.sort(key=lambda r: _sort_key(r.seed))
    return groups, label_keys


def _naming_keys(records: Sequence[RunRecord], label_keys: Sequence[str]) -> list[str]:
    """The fewest of ``label_keys`` that still tell every group apart, for the groups' labels: ``algo`` first, then
    keys every run sets, then the rest; a key is kept only where it splits runs the keys before it do not (a
    method's own settings say nothing once ``algo`` is in the label). Kept in ``label_keys``' order."""

    def parts(ks: Sequence[str]) -> int:
        return len({canon([r.config.get(k, MISSING) for k in ks]) for r in records})

    order = sorted(label_keys, key=lambda k: (k != "algo", any(k not in r.config for r in records), k))
    need, kept = parts(label_keys), []
    for k in order:
        if parts(kept) == need:
            break
        if parts([*kept, k]) > parts(kept):
            kept.append(k)
    return [k for k in label_keys if k in kept]


def _default_label(r: RunRecord) -> str:
    algo, family = r.config.get("algo"), r.config.get("env.family")
    return " / ".join(str(x) for x in (algo, family) if x is not None) or r.run_dir.name


def compute_stats(groups: Sequence[Group], n_boot: int = N_BOOT, seed: int = 0) -> None:
    """Fill each group's :attr:`Group.stats`: IQM and mean with 95% stratified-bootstrap CIs over its seeds
    (rliable, deterministic for a given ``seed``)."""
    for short, _, _ in METRICS:
        scores = {str(i): np.array([r.final[short] for r in g.runs], dtype=np.float64) for i, g in enumerate(groups)}
        est = aggregate_estimates(scores, reps=n_boot, ci=CI_LEVEL, seed=seed)
        for i, g in enumerate(groups):
            g.stats[short] = est[str(i)]


def _profile_figure(groups: Sequence[Group], short: str, title: str, path: Path, n_boot: int = N_BOOT) -> None:
    """Performance profile of one metric: fraction of each group's seeds whose final score exceeds tau."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    scores = {g.label: np.array([r.final[short] for r in g.runs], dtype=np.float64) for g in groups}
    lo, hi = min(float(v.min()) for v in scores.values()), max(float(v.max()) for v in scores.values())
    pad = 0.05 * (hi - lo) if hi > lo else 0.5
    taus = np.linspace(lo - pad, hi + pad, 101)
    profiles, bands = performance_profiles(scores, taus, reps=n_boot, ci=CI_LEVEL)
    fig = Figure(figsize=(7.0, 4.5 + 0.2 * len(groups)), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for g in groups:
        (line,) = ax.plot(taus, profiles[g.label], label=f"{g.label} (n={len(g.runs)} seeds)")
        ax.fill_between(taus, bands[g.label][0], bands[g.label][1], alpha=0.2, color=line.get_color(), linewidth=0)
    ax.set_xlabel(f"final {title} threshold tau")
    ax.set_ylabel("fraction of seeds with score > tau")
    ax.set_title(f"performance profile: {title} ({CI_LEVEL:.0%} stratified-bootstrap bands)")
    ax.grid(True, alpha=0.3)
    fig.legend(loc="outside lower center", fontsize="small", frameon=False)
    from metarelabel.experiments.plot import save_figure

    save_figure(fig, path)


# --------------------------------------------------------------------------------------------------- writing


def _num(x: float, pct: bool) -> str:
    if not math.isfinite(x):
        return "n/a"
    return f"{x:.1%}" if pct else f"{x:.2f}"


def _markdown(groups: Sequence[Group], label_keys: Sequence[str], figures: Sequence[tuple[str, str]]) -> str:
    n_runs = sum(len(g.runs) for g in groups)
    first = groups[0].runs[0].config
    shared = [
        k
        for k in ("algo", "env.family", "preset")
        if all(r.config.get(k) == first.get(k) for g in groups for r in g.runs)
    ]
    lines = ["# Report", ""]
    lines.append(
        f"{n_runs} runs in {len(groups)} group(s)"
        + (f", which differ in: {', '.join(f'`{k}`' for k in label_keys)}" if label_keys else "")
        + (f"; all runs: {', '.join(f'{k}={first.get(k)}' for k in shared)}" if shared else "")
        + "."
    )
    lines += [
        "",
        "A group is one configuration; its runs differ only in `seed` and in keys that do not define an experiment "
        f"({', '.join(f'`{k}`' for k in NON_EXPERIMENT_KEYS)}). Values are the final evaluation on the test tasks "
        "(`eval.json`) over seeds: the interquartile mean (IQM, the mean of the middle 50% of the seeds' scores; "
        "with fewer than 4 seeds it trims nothing and equals the mean) and the mean, each with a "
        f"{CI_LEVEL:.0%} stratified-bootstrap confidence interval (rliable, {N_BOOT} resamples of the seeds; "
        "none with a single seed, and optimistic with few seeds).",
        "",
        "| group | seeds | return IQM | 95% CI | return mean | 95% CI | success IQM | 95% CI | success mean | 95% CI |",
        "|---|---:|---:|---|---:|---|---:|---|---:|---|",
    ]
    for g in groups:
        cells = [g.label.replace("|", "\\|"), str(len(g.runs))]
        for short, _, _ in METRICS:
            for agg in AGGREGATES:
                point, lo, hi = g.stats[short][agg]
                pct = short == "success"
                cells.append(_num(point, pct))
                cells.append(f"[{_num(lo, pct)}, {_num(hi, pct)}]" if len(g.runs) > 1 else "n/a (1 seed)")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    for title, name in figures:
        lines += [f"![{title}]({name})", ""]
    lines += ["## Runs", ""]
    for g in groups:
        lines.append(f"- **{g.label}**: " + ", ".join(f"seed {r.seed} `{r.run_dir}`" for r in g.runs))
    return "\n".join(lines) + "\n"


def _csv(groups: Sequence[Group], label_keys: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    header = ["group", *label_keys, "n_seeds", "seeds"]
    for short, _, _ in METRICS:
        for agg in AGGREGATES:
            header += [f"{short}_{agg}", f"{short}_{agg}_ci_low", f"{short}_{agg}_ci_high"]
    w.writerow([*header, "run_dirs"])
    for g in groups:
        row: list[Any] = [
            g.label,
            *(canon(g.values[k]) if isinstance(g.values[k], (list, dict)) else g.values[k] for k in label_keys),
        ]
        row += [len(g.runs), " ".join(str(s) for s in g.seeds)]
        for short, _, _ in METRICS:
            for agg in AGGREGATES:
                point, lo, hi = g.stats[short][agg]
                row += [repr(point), *((repr(lo), repr(hi)) if len(g.runs) > 1 else ("", ""))]
        w.writerow([*row, ";".join(str(r.run_dir) for r in g.runs)])
    return buf.getvalue()


def output_names(figures: bool = True, profiles: bool = False) -> list[str]:
    """The files :func:`write_report` writes into its output directory (``report.md`` first), so that a caller can
    check the place before the work (``metarelabel report`` does)."""
    names = ["report.md", "report.csv"]
    if figures:
        names += [f"curve_test_{short}.png" for short, _, _ in METRICS]
    if profiles:
        names += [f"profile_test_{short}.png" for short, _, _ in METRICS]
    return names


@dataclass(frozen=True)
class ReportResult:
    """What :func:`write_report` wrote, and the groups it found."""

    groups: list[Group]
    label_keys: list[str]
    files: list[Path]
    markdown: str


def write_report(
    runs: Sequence[Path | str],
    outdir: Path | str,
    group_by: Sequence[str] | None = None,
    figures: bool = True,
    profiles: bool = False,
) -> ReportResult:
    """Group ``runs`` and write ``report.md``, ``report.csv`` and the learning curves into ``outdir``
    (:func:`output_names`), each file atomically.

    Args:
        runs: run directories, or directories searched recursively for them (e.g. a sweep's root).
        outdir: output directory (created).
        group_by: keys in which groups may differ (see :func:`group_runs`); None = the full config minus seed.
        figures: also draw ``curve_test_return.png`` and ``curve_test_success.png``.
        profiles: also draw the performance profiles ``profile_test_return.png`` and ``profile_test_success.png``.

    Raises:
        ReportError: see :func:`find_runs`, :func:`load_record` and :func:`group_runs`; nothing is written then.
    """
    from metarelabel.io import atomic_write_text

    records = [load_record(d) for d in find_runs(runs)]
    groups, label_keys = group_runs(records, group_by)
    compute_stats(groups)
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    figs: list[tuple[str, str]] = []
    if figures:
        from metarelabel.experiments.plot import plot_runs

        label_of = {str(r.run_dir): g.label for g in groups for r in g.runs}
        dirs = [r.run_dir for g in groups for r in g.runs]
        for short, key, title in METRICS:
            name = f"curve_test_{short}.png"
            plot_runs(
                dirs,
                out / name,
                y=key,
                label_by=lambda d, _cfg: label_of[str(d)],
                title=f"{title} (mean and {CI_LEVEL:.0%} bootstrap band over seeds)",
                ignore_keys=("seed", *NON_EXPERIMENT_KEYS),
            )
            files.append(out / name)
            figs.append((title, name))
    if profiles:
        for short, _, title in METRICS:
            name = f"profile_test_{short}.png"
            _profile_figure(groups, short, title, out / name)
            files.append(out / name)
            figs.append((f"{title}: performance profile", name))
    md = _markdown(groups, label_keys, figs)
    atomic_write_text(out / "report.md", md)
    atomic_write_text(out / "report.csv", _csv(groups, label_keys))
    files = [out / "report.md", out / "report.csv", *files]
    return ReportResult(groups, label_keys, files, md)
