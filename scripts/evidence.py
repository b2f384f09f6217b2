"""Evidence pages: results pages generated from committed per-run summaries, every claim judged by one rule.

    .venv/bin/python scripts/evidence.py collect docs/results/evidence-htr-point-robot   # runs/ -> committed data
    .venv/bin/python scripts/evidence.py render  docs/results/evidence-htr-point-robot   # data -> page and figure
    .venv/bin/python scripts/evidence.py check                                           # every page is up to date

A page is a directory ``docs/results/<name>/`` holding ``page.toml`` (its groups, metrics and claims, the prose of
its setting) and ``data/<group>/s<seed>/`` (what ``collect`` wrote: the resolved ``config.json``, the
``progress.csv`` columns the page reads, and ``reeval.json``, the test tasks re-evaluated with ``num_evals``
adaptation runs each). ``render`` writes ``docs/results/<name>.md`` and ``<name>/curves.png`` from the data alone;
``check`` renders every page again and fails when a committed page differs (``tests/test_evidence.py`` runs it).
The rule that words every claim is :mod:`metarelabel.experiments.claims`'s, stated on every page.
"""

from __future__ import annotations

import argparse
import difflib
import json
import shutil
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from metarelabel.experiments.claims import CLAIM_RULE, CONVERGENCE_RULE, convergence, judge
from metarelabel.experiments.stats import aggregate_estimates, curve_band
from metarelabel.io import atomic_write_json, atomic_write_text
from metarelabel.logger import read_progress

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
BASE_COLUMNS = ("Iteration", "Number of env steps total", "Number of train steps total", "time/total_s")
REEVAL_METRICS = ("return_last", "success_last", "success_any")
"""What ``reeval.json`` holds per test task (each the mean over the task's adaptation runs)."""


class EvidenceError(Exception):
    """A page spec or its data is wrong; the message says what and where."""


@dataclass(frozen=True)
class Metric:
    """A seed's score: a re-evaluated quantity (``key`` one of :data:`REEVAL_METRICS`), or with ``window = (a, b)``
    the mean of the run's own evaluations (``progress``) over the iterations in that share of training (``key`` free:
    e.g. an early-training return, ``(0, 1/3)``)."""

    key: str
    progress: str  # the progress.csv column of the same quantity (the run's own evaluations)
    title: str
    percent: bool
    window: tuple[float, float] | None = None

    def fmt(self, x: float) -> str:
        return f"{x:.1%}" if self.percent else f"{x:.3f}"


@dataclass(frozen=True)
class Group:
    key: str
    label: str
    runs: str  # where collect finds the run directories (relative to the repository root)


@dataclass(frozen=True)
class Claim:
    text: str
    source: str
    x: str
    y: str
    kind: str
    metric: str


@dataclass(frozen=True)
class Spec:
    path: Path  # the page's directory
    title: str
    command: str
    setting: str
    notes: str
    num_evals: int
    metrics: tuple[Metric, ...]
    groups: tuple[Group, ...]
    claims: tuple[Claim, ...]
    figure_metric: str

    @property
    def page(self) -> Path:
        return self.path.parent / f"{self.path.name}.md"

    @property
    def data(self) -> Path:
        return self.path / "data"

    def metric(self, key: str) -> Metric:
        return next(m for m in self.metrics if m.key == key)


def _fields(table: dict[str, Any], where: str, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> None:
    missing = [k for k in required if k not in table]
    unknown = sorted(set(table) - set(required) - set(optional))
    if missing or unknown:
        raise EvidenceError(f"{where}: missing {missing}, unknown {unknown} (allowed: {[*required, *optional]})")


def load_spec(page_dir: Path | str) -> Spec:
    """Read and check ``page_dir/page.toml``; an :class:`EvidenceError` names the first thing wrong."""
    path = Path(page_dir)
    f = path / "page.toml"
    try:
        raw = tomllib.loads(f.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise EvidenceError(f"{f}: {e}") from e
    _fields(
        raw, str(f), ("title", "command", "setting", "metrics", "groups", "claims"), ("notes", "num_evals", "figure")
    )
    metrics = []
    for i, m in enumerate(raw["metrics"]):
        where = f"{f}: metrics[{i}]"
        _fields(m, where, ("key", "progress", "title"), ("percent", "window"))
        window = None
        if "window" in m:
            w = m["window"]
            if not (isinstance(w, list) and len(w) == 2 and 0.0 <= float(w[0]) < float(w[1]) <= 1.0):
                raise EvidenceError(f"{where}.window must be [a, b] with 0 <= a < b <= 1, got {w!r}")
            window = (float(w[0]), float(w[1]))
        elif m["key"] not in REEVAL_METRICS:
            raise EvidenceError(f"{where}.key must be one of {REEVAL_METRICS} (or give a window), got {m['key']!r}")
        metrics.append(Metric(m["key"], m["progress"], m["title"], bool(m.get("percent", False)), window))
    mkeys = [m.key for m in metrics]
    if len(set(mkeys)) != len(mkeys):
        raise EvidenceError(f"{f}: metric keys must be distinct, got {mkeys}")
    groups = []
    for i, g in enumerate(raw["groups"]):
        _fields(g, f"{f}: groups[{i}]", ("key", "label", "runs"))
        groups.append(Group(g["key"], g["label"], g["runs"]))
    keys = [g.key for g in groups]
    if len(set(keys)) != len(keys):
        raise EvidenceError(f"{f}: group keys must be distinct, got {keys}")
    claims = []
    for i, c in enumerate(raw["claims"]):
        _fields(c, f"{f}: claims[{i}]", ("text", "source", "x", "y", "kind", "metric"))
        for side in ("x", "y"):
            if c[side] not in keys:
                raise EvidenceError(f"{f}: claims[{i}].{side} must be a group key {keys}, got {c[side]!r}")
        if c["metric"] not in [m.key for m in metrics]:
            raise EvidenceError(f"{f}: claims[{i}].metric must be one of the page's metrics, got {c['metric']!r}")
        claims.append(Claim(c["text"], c["source"], c["x"], c["y"], c["kind"], c["metric"]))
    figure = raw.get("figure", metrics[0].key if metrics else "")
    if figure not in [m.key for m in metrics]:
        raise EvidenceError(f"{f}: figure must be one of the page's metrics, got {figure!r}")
    return Spec(
        path,
        raw["title"],
        raw["command"],
        raw["setting"].strip(),
        raw.get("notes", "").strip(),
        int(raw.get("num_evals", 10)),
        tuple(metrics),
        tuple(groups),
        tuple(claims),
        figure,
    )


# ---------------------------------------------------------------------------------------------------- collect


def _run_dirs(root: Path) -> list[tuple[int, Path]]:
    from metarelabel.experiments.report import ReportError, find_runs

    try:
        found = find_runs([root])
    except ReportError as e:
        raise EvidenceError(f"{e} (run the page's command first)") from e
    out = []
    for d in found:
        seed = json.loads((d / "config.json").read_text())["seed"]
        out.append((int(seed), d))
    seeds = [s for s, _ in out]
    if len(set(seeds)) != len(seeds):
        raise EvidenceError(f"{root}: two runs with the same seed ({sorted(seeds)})")
    return sorted(out)


def reevaluate(run_dir: Path, num_evals: int) -> dict[str, Any]:
    """The test tasks re-evaluated with ``num_evals`` adaptation runs each (the run's own protocol, seed 0)."""
    from metarelabel.api import load_run

    res = load_run(run_dir).evaluate(num_evals=num_evals)["test"]
    per_task = {
        "return_last": res.last_return.mean(axis=1),
        "success_last": res.last_success.mean(axis=1),
        "success_any": res.any_success.mean(axis=1),
    }
    return {
        "num_evals": num_evals,
        "eval_seed": 0,
        "n_test_tasks": int(res.returns.shape[0]),
        "per_task": {k: [round(float(v), 6) for v in a] for k, a in per_task.items()},
    }


def collect(spec: Spec) -> None:
    """Summarise every finished run of every group into ``spec.data`` (replacing what was there)."""
    from metarelabel.experiments.bench import machine

    columns = [*BASE_COLUMNS, *dict.fromkeys(m.progress for m in spec.metrics)]
    staged = spec.path / "data.tmp"  # the committed data is replaced only once every run is summarised
    shutil.rmtree(staged, ignore_errors=True)
    try:
        _collect_into(spec, staged, columns)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    m = machine()
    atomic_write_json(staged / "machine.json", {k: m[k] for k in ("python", "torch", "platform", "cpu_capabilities")})
    shutil.rmtree(spec.data, ignore_errors=True)
    staged.rename(spec.data)


def _collect_into(spec: Spec, staged: Path, columns: list[str]) -> None:
    for g in spec.groups:
        runs = _run_dirs(ROOT / g.runs)
        for seed, d in runs:
            if not (d / "eval.json").is_file():
                raise EvidenceError(f"{d}: the run has not finished (no eval.json); finish it before collecting")
            out = staged / g.key / f"s{seed}"
            out.mkdir(parents=True)
            shutil.copyfile(d / "config.json", out / "config.json")
            prog = read_progress(d / "progress.csv")
            missing = [c for c in columns if c not in prog]
            if missing:
                raise EvidenceError(f"{d}/progress.csv lacks the page's columns {missing}")
            lines = [",".join(columns)]
            for i in range(len(prog["Iteration"])):
                lines.append(",".join(repr(round(float(prog[c][i]), 6)) for c in columns))
            atomic_write_text(out / "progress.csv", "\n".join(lines) + "\n")
            atomic_write_json(out / "reeval.json", reevaluate(d, spec.num_evals))
            print(f"{g.key} s{seed}: {d}")


# ---------------------------------------------------------------------------------------------------- render


@dataclass
class RunData:
    seed: int
    config: dict[str, Any]
    progress: dict[str, np.ndarray]
    reeval: dict[str, Any]

    def score(self, m: Metric) -> float:
        if m.window is None:
            return float(np.mean(self.reeval["per_task"][m.key]))
        curve = self.progress[m.progress]
        n = curve.size
        inside = np.zeros(n, bool)
        inside[int(np.floor(m.window[0] * n)) : int(np.ceil(m.window[1] * n))] = True
        return float(np.nanmean(curve[inside & np.isfinite(curve)]))


def load_data(spec: Spec) -> dict[str, list[RunData]]:
    out: dict[str, list[RunData]] = {}
    for g in spec.groups:
        d = spec.data / g.key
        if not d.is_dir():
            raise EvidenceError(f"{d}: no data for group {g.key!r}; run `scripts/evidence.py collect {spec.path}`")
        runs = []
        for s in sorted(d.glob("s*"), key=lambda p: int(p.name[1:])):
            runs.append(
                RunData(
                    int(s.name[1:]),
                    json.loads((s / "config.json").read_text()),
                    read_progress(s / "progress.csv"),
                    json.loads((s / "reeval.json").read_text()),
                )
            )
        out[g.key] = runs
    return out


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def _ci(est: tuple[float, float, float], m: Metric) -> str:
    return f"{m.fmt(est[0])} [{m.fmt(est[1])}, {m.fmt(est[2])}]"


def _budget(runs: list[RunData]) -> str:
    r = runs[0]
    c = r.config["collect"]
    train = int(r.progress["Number of train steps total"][-1])
    env = int(r.progress["Number of env steps total"][-1])
    return (
        f"{c['num_iterations']} iterations x {c['num_train_steps_per_itr']} gradient steps = {train:,} gradient "
        f"steps, {env:,} env steps"
    )


def _convergence_cell(runs: list[RunData], m: Metric) -> tuple[bool, str]:
    bad = []
    for r in runs:
        c = convergence(r.progress[m.progress])
        if not c.converged:
            why = "collapsed" if c.collapsed else f"change {c.change:+.3f} > {c.tolerance:.3f}"
            bad.append(f"s{r.seed} ({why})")
    ok = not bad
    return ok, ("every seed" if ok else "no: " + ", ".join(bad))


def render(spec: Spec, figures: bool = True) -> str:
    """The page's markdown (and, with ``figures``, its curve figure) from the committed data alone."""
    data = load_data(spec)
    labels = {g.key: g.label for g in spec.groups}
    lines = [f"# {spec.title}", "", "```bash", spec.command, "```", ""]
    lines += [
        "This page is generated by `scripts/evidence.py render` from the per-run summaries committed under "
        f"`{_rel(spec.path)}/data/` (resolved config, the progress columns it reads, the "
        "re-evaluation); `tests/test_evidence.py` fails when a number here differs from what they give.",
        "",
        "## Setting",
        "",
        spec.setting,
        "",
    ]
    machine = json.loads((spec.data / "machine.json").read_text())
    lines += ["## Budget, seeds, wall time", ""]
    lines += ["| method | seeds | budget per run | wall time per run (min) |", "|---|---|---|---|"]
    for g in spec.groups:
        runs = data[g.key]
        wall = [float(r.progress["time/total_s"][-1]) / 60 for r in runs]
        lines.append(
            f"| {g.label} | {', '.join(str(r.seed) for r in runs)} | {_budget(runs)} "
            f"| {min(wall):.1f}-{max(wall):.1f} |"
        )
    caps = machine.get("cpu_capabilities", {})
    lines += [
        "",
        f"Wall times as measured by the runs themselves on the machine that ran them (torch {machine['torch']}, "
        f"{machine['platform']}, CPU {caps.get('model', 'unknown')}), two runs at a time, one torch thread each.",
        "",
        f"## Result: the test tasks re-evaluated with {spec.num_evals} adaptation runs each",
        "",
        "A seed's score is the mean over the test tasks of the metric over its adaptation runs. IQM and mean over "
        "seeds with 95% stratified-bootstrap CIs (rliable, 2000 replications).",
        "",
    ]
    scores = {g.key: {m.key: np.array([r.score(m) for r in data[g.key]]) for m in spec.metrics} for g in spec.groups}
    head = "| method | seeds | " + " | ".join(f"{m.title}: IQM [95% CI] | mean [95% CI]" for m in spec.metrics) + " |"
    lines += [head, "|---|---:|" + "---:|---:|" * len(spec.metrics)]
    for g in spec.groups:
        cells = []
        for m in spec.metrics:
            est = aggregate_estimates({"g": scores[g.key][m.key]})["g"]
            cells += [_ci(est["iqm"], m), _ci(est["mean"], m)]
        lines.append(f"| {g.label} | {len(data[g.key])} | " + " | ".join(cells) + " |")
    for m in spec.metrics:
        if m.window is not None:
            lines += [
                "",
                f"*{m.title}*: not re-evaluated; a seed's score is the mean of its own evaluations (`{m.progress}`) "
                f"over the iterations in [{m.window[0]:.0%}, {m.window[1]:.0%}] of its training.",
            ]
    lines += ["", "Per seed:", ""]
    seeds = sorted({r.seed for g in spec.groups for r in data[g.key]})
    lines += ["| method | metric | " + " | ".join(f"s{s}" for s in seeds) + " |", "|---|---|" + "---:|" * len(seeds)]
    for g in spec.groups:
        for m in spec.metrics:
            by_seed = {r.seed: r.score(m) for r in data[g.key]}
            lines.append(
                f"| {g.label} | {m.title} | "
                + " | ".join(m.fmt(by_seed[s]) if s in by_seed else "–" for s in seeds)
                + " |"
            )
    lines += ["", "## Has each method converged?", "", CONVERGENCE_RULE, ""]
    lines += ["| method | " + " | ".join(f"converged on {m.title}" for m in spec.metrics) + " |"]
    lines += ["|---|" + "---|" * len(spec.metrics)]
    conv: dict[tuple[str, str], bool] = {}
    for g in spec.groups:
        cells = []
        for m in spec.metrics:
            ok, cell = _convergence_cell(data[g.key], m)
            conv[g.key, m.key] = ok
            cells.append(cell)
        lines.append(f"| {g.label} | " + " | ".join(cells) + " |")
    lines += ["", "## What holds", ""]
    if spec.claims:
        lines += [CLAIM_RULE, ""]
        lines += ["| claim | source | metric | P(X > Y) [95% CI] | verdict | why |", "|---|---|---|---:|---|---|"]
    else:
        lines += ["This page judges no claim: it asks only whether each method converges."]
    for c in spec.claims:
        m = spec.metric(c.metric)
        v = judge(c.kind, scores[c.x][c.metric], scores[c.y][c.metric], conv[c.y, c.metric])
        poi = "–" if v.poi is None else f"{v.poi[0]:.2f} [{v.poi[1]:.2f}, {v.poi[2]:.2f}]"
        text = f"{c.text} (X = {labels[c.x]}, Y = {labels[c.y]}, {c.kind})"
        lines.append(f"| {text} | {c.source} | {m.title} | {poi} | **{v.verdict}** | {v.reason} |")
    fig = spec.path / "curves.png"
    lines += [
        "",
        f"![{spec.metric(spec.figure_metric).title}]({spec.path.name}/curves.png)",
        "",
        f"The figure: each method's own evaluations during training ({spec.metric(spec.figure_metric).title}, one "
        "adaptation run per test task), mean over seeds with a 95% bootstrap band.",
    ]
    if spec.notes:
        lines += ["", "## Notes", "", spec.notes]
    if figures:
        _figure(spec, data, fig)
    return "\n".join(lines) + "\n"


def _figure(spec: Spec, data: dict[str, list[RunData]], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    m = spec.metric(spec.figure_metric)
    fig = Figure(figsize=(7, 4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for g in spec.groups:
        runs = data[g.key]
        x = runs[0].progress["Number of env steps total"]
        ok = np.isfinite(runs[0].progress[m.progress])
        curves = np.stack([r.progress[m.progress][ok] for r in runs])
        mean, lo, hi = curve_band(curves)
        ax.plot(x[ok], mean, label=f"{g.label} ({len(runs)} seeds)")
        ax.fill_between(x[ok], lo, hi, alpha=0.2)
    ax.set_xlabel("env steps")
    ax.set_ylabel(m.title)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


# ---------------------------------------------------------------------------------------------------- check


def pages() -> list[Path]:
    return sorted(p.parent for p in RESULTS.glob("*/page.toml"))


def check() -> list[str]:
    """The pages whose committed markdown differs from a fresh render, each with its diff."""
    problems = []
    for d in pages():
        spec = load_spec(d)
        fresh = render(spec, figures=False)
        old = spec.page.read_text(encoding="utf-8") if spec.page.is_file() else ""
        if fresh != old:
            diff = "".join(difflib.unified_diff(old.splitlines(True), fresh.splitlines(True), str(spec.page), "fresh"))
            problems.append(diff)
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("collect", "render"):
        p = sub.add_parser(name)
        p.add_argument("page", type=Path, help="the page's directory, docs/results/<name>")
    sub.add_parser("check")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "check":
            problems = check()
            for p in problems:
                print(p)
            print(f"{len(pages())} evidence pages, {len(problems)} out of date")
            return 1 if problems else 0
        spec = load_spec(args.page.resolve())
        if args.cmd == "collect":
            collect(spec)
        text = render(spec)
        atomic_write_text(spec.page, text)
        print(f"wrote {_rel(spec.page)}")
        return 0
    except EvidenceError as e:
        print(f"evidence: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
