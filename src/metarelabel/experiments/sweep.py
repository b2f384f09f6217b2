"""Grids of runs from a spec file: ``metarelabel sweep SPEC``.

A spec (TOML or JSON, see ``docs/sweeps.md``) names a base preset, the algorithms, the seeds, fixed overrides and
``[axes]``: dotted config keys with lists of values whose cartesian product is the grid. Every point of
``algos x axes x seeds`` becomes an ordinary run directory ``<root>/<algo>/<axis>=<value>,.../s<seed>``, trained by
:func:`metarelabel.train.train`.

The whole spec is expanded and every point's config validated before anything runs. A rerun of the same spec
skips finished points, resumes points that have a checkpoint and starts the others afresh, so an interrupted sweep
is continued by running the same command again. A point that fails is reported with its error (the traceback goes
to ``<run_dir>/error.txt``) and does not stop the others.

Backends: ``local`` runs each point in a process of its own (``multiprocessing`` with the ``spawn`` context, at
most ``--workers`` at once, no extra dependency), so a worker that dies (``kill -9``, the OOM killer) fails its
point only; ``ray`` runs them as Ray Tune trials on an existing cluster or a local Ray instance
(needs the ``ray`` extra; Ray is imported only by that backend).
"""

from __future__ import annotations

import difflib
import itertools
import json
import multiprocessing
import os
import signal
import threading
import time
import tomllib
import traceback
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any, Literal

from metarelabel.algorithms import get_algorithm
from metarelabel.config.presets import apply_overrides, from_dict, make_config
from metarelabel.config.schema import ConfigError, RunConfig, flatten_dict, to_dict
from metarelabel.config.validate import validate
from metarelabel.experiments.naming import NON_EXPERIMENT_KEYS, config_differences, dir_token, format_value, short_keys

__all__ = [
    "ERROR_FILE",
    "PointOutcome",
    "Resources",
    "SweepPlan",
    "SweepPoint",
    "SweepSpec",
    "SweepSummary",
    "execute_point",
    "load_spec",
    "parse_spec",
    "plan_sweep",
    "run_sweep",
]

ERROR_FILE = "error.txt"
"""Written into a point's run directory when the point fails: the full traceback."""

SPEC_KEYS = ("family", "preset", "algo", "algos", "seeds", "axes", "overrides", "root", "resources", "seed_batch")
RESERVED_AXES = {
    "seed": "use seeds = [...]",
    "algo": "use algos = [...]",
    "preset": "set preset at the top level (one preset per sweep)",
    "env.family": "set family at the top level (one family per sweep)",
}

FINAL_KEYS: tuple[str, ...] = ("AverageReturn_all_test_tasks", "eval_test/success_last")
"""Final-evaluation keys a sweep prints per finished point."""

Action = Literal["run", "resume", "skip"]
Status = Literal["done", "resumed", "skipped", "failed", "interrupted", "not started"]
STATUSES: tuple[Status, ...] = ("done", "skipped", "resumed", "failed", "interrupted", "not started")


# --------------------------------------------------------------------------------------------------- the spec


@dataclass(frozen=True)
class Resources:
    """What one point (trial) asks of a Ray cluster (``[resources]``); the local backend ignores it."""

    cpus: float = 1.0
    """CPUs reserved per trial; the trial's torch threads are ``max(1, int(cpus))``."""
    gpus: float = 0.0
    """GPUs reserved per trial (fractions share a GPU)."""


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep spec. Build it with :func:`load_spec` or :func:`parse_spec`."""

    family: str
    preset: str
    algos: tuple[str, ...]
    seeds: tuple[int, ...]
    axes: tuple[tuple[str, tuple[Any, ...]], ...]
    """``(dotted key, values)`` in the order of the spec; the grid is their cartesian product."""
    overrides: dict[str, Any]
    """Dotted key -> value, applied to every point before its axis values."""
    root: Path
    """Output root; a relative path is relative to the current directory."""
    resources: Resources = field(default_factory=Resources)
    seed_batch: bool = False
    """Local backend: train the seeds of each (algo, axes) point together in one worker, their gradient steps
    batched where the algorithm allows (:func:`metarelabel.train.train_seeds`)."""
    source: str = "<spec>"
    """Where the spec came from (for error messages)."""


def _canon(v: Any) -> str:
    return json.dumps(v, sort_keys=True, default=str)


def parse_spec(data: Mapping[str, Any], source: str = "<spec>") -> SweepSpec:
    """Check the shape of a spec mapping (as read from TOML or JSON) and build a :class:`SweepSpec`.

    This checks the spec's own fields; the configs of the points are checked by :func:`plan_sweep`.

    Raises:
        ConfigError: naming the spec and the offending field.
    """

    def err(msg: str) -> ConfigError:
        return ConfigError(f"sweep spec {source}: {msg}")

    if not isinstance(data, Mapping):
        raise err(f"must be a table/object, got {type(data).__name__}")
    for k in data:
        if k not in SPEC_KEYS:
            close = difflib.get_close_matches(str(k), SPEC_KEYS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise err(f"unknown field {k!r}{hint}; valid: {', '.join(SPEC_KEYS)}")

    def string(name: str, default: str | None) -> str:
        v = data.get(name, default)
        if not isinstance(v, str) or not v:
            raise err(f"{name} must be a non-empty string, got {v!r}")
        return v

    family = string("family", "point-robot")
    preset = string("preset", "fast")
    if "algo" in data and "algos" in data:
        raise err("give either algo = '...' or algos = [...], not both")
    if "algos" in data:
        algos_raw = data["algos"]
        if not isinstance(algos_raw, list) or not algos_raw or not all(isinstance(a, str) for a in algos_raw):
            raise err(f"algos must be a non-empty list of strings, got {algos_raw!r}")
        algos = tuple(algos_raw)
    else:
        algos = (string("algo", "pearl"),)
    if len(set(algos)) != len(algos):
        raise err(f"algos has duplicates: {list(algos)}")
    for a in algos:
        try:
            get_algorithm(a)
        except ConfigError as e:
            raise err(str(e)) from None

    seeds_raw = data.get("seeds", [0])
    if (
        not isinstance(seeds_raw, list)
        or not seeds_raw
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds_raw)
    ):
        raise err(f"seeds must be a non-empty list of non-negative integers, got {seeds_raw!r}")
    if len(set(seeds_raw)) != len(seeds_raw):
        raise err(f"seeds has duplicates: {seeds_raw}")

    if "root" not in data:
        raise err("root (the output directory of the sweep's runs) is required")
    root = Path(string("root", None))

    axes_raw = data.get("axes", {})
    if not isinstance(axes_raw, Mapping):
        raise err(f"axes must be a table of key = [values], got {axes_raw!r}")
    axes: list[tuple[str, tuple[Any, ...]]] = []
    for key, values in flatten_dict(axes_raw).items():
        if key in RESERVED_AXES:
            raise err(f"axes.{key}: not an axis; {RESERVED_AXES[key]}")
        if key in NON_EXPERIMENT_KEYS:
            raise err(f"axes.{key}: does not define an experiment (runs differing in it are the same experiment)")
        if not isinstance(values, list) or not values:
            raise err(f"axes.{key} must be a non-empty list of values, got {values!r}")
        if len({_canon(v) for v in values}) != len(values):
            raise err(f"axes.{key} has duplicate values: {values}")
        axes.append((key, tuple(values)))

    overrides_raw = data.get("overrides", {})
    if not isinstance(overrides_raw, Mapping):
        raise err(f"overrides must be a table of key = value, got {overrides_raw!r}")
    overrides = flatten_dict(overrides_raw)
    for key in overrides:
        if key in RESERVED_AXES:
            raise err(f"overrides.{key}: {RESERVED_AXES[key]}")
        if key in dict(axes):
            raise err(f"{key} is both an axis and an override")

    seed_batch = data.get("seed_batch", False)
    if not isinstance(seed_batch, bool):
        raise err(f"seed_batch must be true or false, got {seed_batch!r}")
    res_raw = data.get("resources", {})
    if not isinstance(res_raw, Mapping):
        raise err(f"resources must be a table (cpus, gpus), got {res_raw!r}")
    for k in res_raw:
        if k not in ("cpus", "gpus"):
            raise err(f"resources.{k}: unknown; valid: cpus, gpus")
    cpus, gpus = res_raw.get("cpus", 1), res_raw.get("gpus", 0)
    for name, v, low in (("cpus", cpus, 0.0), ("gpus", gpus, -1.0)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > low:
            raise err(f"resources.{name} must be a number {'> 0' if low == 0 else '>= 0'}, got {v!r}")
    return SweepSpec(
        family=family,
        preset=preset,
        algos=algos,
        seeds=tuple(seeds_raw),
        axes=tuple(axes),
        overrides=overrides,
        root=root,
        resources=Resources(float(cpus), float(gpus)),
        seed_batch=seed_batch,
        source=source,
    )


def load_spec(path: Path | str) -> SweepSpec:
    """Read a spec file: ``.toml`` (stdlib ``tomllib``) or ``.json``.

    Raises:
        ConfigError: the file is missing, unparsable or not a valid spec.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"sweep spec {path}: no such file")
    text = path.read_bytes()
    try:
        if path.suffix == ".json":
            data = json.loads(text)
        elif path.suffix == ".toml":
            data = tomllib.loads(text.decode("utf-8"))
        else:
            raise ConfigError(f"sweep spec {path}: unknown format {path.suffix!r}; use .toml or .json")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"sweep spec {path}: cannot parse ({e})") from e
    return parse_spec(data, source=str(path))


# --------------------------------------------------------------------------------------------------- planning


@dataclass(frozen=True)
class SweepPoint:
    """One run of the grid."""

    algo: str
    seed: int
    assignment: tuple[tuple[str, Any], ...]
    """``(dotted key, value)`` of each axis at this point."""
    config: RunConfig
    run_dir: Path

    @property
    def label(self) -> str:
        """``pearl kl_lambda=0.1 s0``: what a person reads in the sweep's output."""
        names = short_keys([k for k, _ in self.assignment])
        parts = [self.algo, *(f"{names[k]}={format_value(v)}" for k, v in self.assignment), f"s{self.seed}"]
        return " ".join(parts)


def _available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def expand(spec: SweepSpec, num_threads: int = 1) -> list[SweepPoint]:
    """All points of the grid (algo, then axes, then seed), each config built and validated.

    Args:
        spec: the sweep.
        num_threads: torch threads of each run, unless the spec's overrides set ``num_threads``.

    Raises:
        ConfigError: a point's config is invalid (the message names the point), or two points share a run dir.
    """
    keys = [k for k, _ in spec.axes]
    names = short_keys(keys)
    points: list[SweepPoint] = []
    seen: dict[Path, str] = {}
    for algo in spec.algos:
        try:
            base = make_config(spec.family, preset=spec.preset, algo=algo)
            base = apply_overrides(base, spec.overrides)
        except ConfigError as e:
            raise ConfigError(f"sweep spec {spec.source}: {e}") from e
        for values in itertools.product(*(v for _, v in spec.axes)):
            assignment = tuple(zip(keys, values, strict=True))
            sub = ",".join(f"{names[k]}={dir_token(v)}" for k, v in assignment)
            for seed in spec.seeds:
                extra: dict[str, Any] = {"seed": seed, "progress_bar": False}
                if "num_threads" not in spec.overrides:
                    extra["num_threads"] = num_threads
                run_dir = spec.root / algo / sub / f"s{seed}" if sub else spec.root / algo / f"s{seed}"
                point = SweepPoint(algo, seed, assignment, base, run_dir)
                try:
                    cfg = validate(apply_overrides(apply_overrides(base, dict(assignment)), extra))
                except ConfigError as e:
                    raise ConfigError(f"sweep spec {spec.source}: point {point.label}: {e}") from e
                if run_dir in seen:
                    raise ConfigError(
                        f"sweep spec {spec.source}: points {seen[run_dir]} and {point.label} map to the same run "
                        f"directory {run_dir}; make the axis values distinct"
                    )
                seen[run_dir] = point.label
                points.append(replace(point, config=cfg))
    return points


def _progress_complete(run_dir: Path, n_iterations: int) -> bool:
    from metarelabel.logger import PROGRESS_FILE, read_progress

    path = run_dir / PROGRESS_FILE
    if not path.is_file():
        return False
    it = read_progress(path).get("Iteration")
    return it is not None and it.dtype.kind == "f" and len(it) == n_iterations and it[-1] == n_iterations - 1


def point_action(point: SweepPoint) -> Action:
    """What a (re)run does with this point: ``skip`` it (finished), ``resume`` it (has a checkpoint) or ``run`` it.

    Raises:
        ConfigError: the run directory holds a run of another experiment (its ``config.json`` differs from the
            point's in a key other than :data:`metarelabel.experiments.naming.NON_EXPERIMENT_KEYS`).
    """
    d = point.run_dir
    cfg_path = d / "config.json"
    if cfg_path.is_file():
        try:
            saved = json.loads(cfg_path.read_text())
            from_dict(saved)
        except (ValueError, OSError) as e:
            raise ConfigError(f"{cfg_path} is not a readable run config ({e}); move {d} away") from e
        diff = config_differences(saved, to_dict(point.config), ignore=NON_EXPERIMENT_KEYS)
        if diff:
            raise ConfigError(
                f"{d} holds a run of another config (differs in {', '.join(diff)}) than point {point.label}; "
                "move it away or give the sweep another root"
            )
        if (d / "eval.json").is_file() and _progress_complete(d, point.config.collect.num_iterations):
            return "skip"
        if (d / "checkpoints" / "last.pt").is_file():
            return "resume"
    return "run"


@dataclass(frozen=True)
class SweepPlan:
    """The points of a sweep with what a run would do to each, and the worker layout."""

    spec: SweepSpec
    points: list[SweepPoint]
    actions: list[Action]
    workers: int
    """Parallel local worker processes (``min(--workers, points to do)``)."""
    num_threads: int
    """torch threads per point started afresh."""
    backend: Literal["local", "ray"] = "local"

    def todo(self) -> list[tuple[SweepPoint, Action]]:
        return [(p, a) for p, a in zip(self.points, self.actions, strict=True) if a != "skip"]

    def format(self) -> str:
        """The points, their actions and run dirs, one a line (``--dry-run``)."""
        n = {a: self.actions.count(a) for a in ("run", "resume", "skip")}
        if self.backend == "ray":
            r = self.spec.resources
            layout = f"Ray trials of {r.cpus:g} CPU(s), {r.gpus:g} GPU(s), {self.num_threads} torch thread(s) each"
        else:
            layout = f"{self.workers} worker(s) x {self.num_threads} torch thread(s)"
        lines = [
            f"{len(self.points)} points: {n['run']} to run, {n['resume']} to resume, {n['skip']} finished; {layout}"
        ]
        width = max((len(p.label) for p in self.points), default=0)
        for p, a in zip(self.points, self.actions, strict=True):
            lines.append(f"  {a:<6} {p.label:<{width}}  {p.run_dir}")
        return "\n".join(lines)


def plan_sweep(
    spec: SweepSpec,
    workers: int | None = None,
    backend: Literal["local", "ray"] = "local",
    cores: int | None = None,
    seed_batch: bool | None = None,
) -> SweepPlan:
    """Expand and validate the whole sweep and decide, for each point, whether it runs, resumes or is skipped.

    Threads: on the local backend, ``max(1, cores // W)`` per point where ``W = min(workers, points to do)`` (seed
    groups to do with ``seed_batch``, default the spec's); on
    Ray, ``max(1, int(resources.cpus))``. A ``num_threads`` in the spec's overrides wins over both.

    Raises:
        ConfigError: an invalid spec, point config or worker count, or a run dir of another experiment.
    """
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    cores = cores or _available_cores()
    want = workers or cores
    points = expand(spec)  # validate everything (with 1 thread) before looking at the disk
    actions = [point_action(p) for p in points]
    n_todo = sum(a != "skip" for a in actions)
    if backend == "local" and (spec.seed_batch if seed_batch is None else seed_batch):  # a worker per seed group
        n_todo = len(seed_groups([(p, a) for p, a in zip(points, actions, strict=True) if a != "skip"], True))
    active = max(1, min(want, n_todo))
    threads = max(1, int(spec.resources.cpus)) if backend == "ray" else max(1, cores // active)
    if "num_threads" in spec.overrides:
        threads = points[0].config.num_threads
    elif threads != 1:
        points = expand(spec, num_threads=threads)
    return SweepPlan(spec, points, actions, active, threads, backend)


# --------------------------------------------------------------------------------------------------- running


@dataclass(frozen=True)
class PointOutcome:
    """What happened to one point."""

    point: SweepPoint
    status: Status
    error: str | None = None
    seconds: float = 0.0
    final: dict[str, float] = field(default_factory=dict)
    """Final test return and success (when the point finished)."""
    traceback: Path | None = None
    """The ``error.txt`` this attempt wrote (None when it wrote none: a directory in use, a worker that died)."""


@dataclass
class SweepSummary:
    """Every point's outcome; :meth:`format` is the summary printed at the end of a sweep."""

    root: Path
    outcomes: list[PointOutcome]
    seconds: float = 0.0

    def counts(self) -> dict[str, int]:
        return {s: sum(o.status == s for o in self.outcomes) for s in STATUSES}

    @property
    def failed(self) -> list[PointOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]

    @property
    def exit_code(self) -> int:
        """0 if every point is finished, 1 if one failed, 130 if the sweep was interrupted (and none failed)."""
        c = self.counts()
        if c["failed"]:
            return 1
        if c["interrupted"] or c["not started"]:
            return 130
        return 0

    def format(self) -> str:
        c = self.counts()
        shown = ", ".join(f"{c[s]} {s}" for s in STATUSES if c[s] or s in ("done", "skipped", "resumed", "failed"))
        lines = [f"sweep {self.root}: {len(self.outcomes)} points: {shown} ({self.seconds:.1f} s)"]
        for o in self.failed:
            # cite only a traceback this attempt wrote and that is there (not a stale one of an earlier attempt)
            tb = f" (traceback: {o.traceback})" if o.traceback is not None and o.traceback.is_file() else ""
            lines.append(f"  FAILED {o.point.label}: {o.error}{tb}")
        if c["interrupted"] or c["not started"]:
            lines.append("  interrupted: run the same command again to resume")
        return "\n".join(lines)


def _task(point: SweepPoint, action: Action) -> dict[str, Any]:
    """A picklable, JSON-able description of a point for a worker process or a Ray trial."""
    return {
        "label": point.label,
        "run_dir": str(point.run_dir.absolute()),
        "action": action,
        "config": to_dict(point.config),
    }


def execute_point(task: Mapping[str, Any]) -> dict[str, Any]:
    """Train one point in this process; never raises for a failure of the run itself.

    Args:
        task: from :func:`_task`: ``run_dir``, ``action`` (``run`` = start afresh, replacing what a run left in the
            directory; ``resume`` = continue from ``checkpoints/last.pt``) and ``config``.

    Returns:
        ``{"status", "error", "seconds", "final", "traceback"}``; status is ``done``, ``resumed``, ``failed`` (the
        traceback is written to ``<run_dir>/error.txt``, whose path is ``traceback``; None when nothing was written,
        as for a directory in use by another process) or ``interrupted`` (SIGINT/SIGTERM; a checkpoint was written).
    """
    return execute_points([task])[0]


def execute_points(tasks: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """:func:`execute_point` for the seeds of one point trained together (:func:`metarelabel.train.train_seeds`,
    all with the same action): one result per task. A failure fails every point of the group."""
    from metarelabel.runlock import RunDirBusy
    from metarelabel.train import TrainingInterrupted, train, train_seeds

    dirs = [Path(t["run_dir"]) for t in tasks]
    t0 = time.perf_counter()
    resume = tasks[0]["action"] == "resume"
    outs: list[dict[str, Any]] = [
        {"status": "failed", "error": None, "seconds": 0.0, "final": {}, "traceback": None} for _ in tasks
    ]
    try:
        if len(tasks) > 1:
            cfgs = None if resume else [from_dict(t["config"]) for t in tasks]
            results = train_seeds(cfgs, dirs, overwrite=True, resume=resume, quiet=True)
        elif resume:
            results = [train(None, run_dir=dirs[0], resume=True, quiet=True)]
        else:
            results = [train(from_dict(tasks[0]["config"]), run_dir=dirs[0], overwrite=True, quiet=True)]
        for out, result, d in zip(outs, results, dirs, strict=True):
            out["status"] = "resumed" if resume else "done"
            out["final"] = {k: float(result.final_eval[k]) for k in FINAL_KEYS if k in result.final_eval}
            (d / ERROR_FILE).unlink(missing_ok=True)  # a failure of an earlier try
    except TrainingInterrupted as e:
        for out in outs:
            out.update(status="interrupted", error=str(e))
    except RunDirBusy as e:  # another process owns a directory: write nothing into it
        for out in outs:
            out.update(status="failed", error=f"{type(e).__name__}: {e}")
    except Exception as e:
        tb = traceback.format_exc()
        group = " (trained with its other seeds)" if len(tasks) > 1 else ""
        for out, t, d in zip(outs, tasks, dirs, strict=True):
            out.update(status="failed", error=f"{type(e).__name__}: {e}")
            try:
                from metarelabel.io import atomic_write_text

                d.mkdir(parents=True, exist_ok=True)
                atomic_write_text(d / ERROR_FILE, f"{t.get('label', d)}{group}\n\n{tb}")
                out["traceback"] = str(d / ERROR_FILE)
            except OSError:
                pass
    for out in outs:
        out["seconds"] = time.perf_counter() - t0
    return outs


def seed_groups(todo: Sequence[tuple[SweepPoint, Action]], batch: bool) -> list[list[tuple[SweepPoint, Action]]]:
    """The units a local worker trains: with ``batch``, the seeds of each (algo, axes) point that share an
    action and whose algorithm has a seed-batched step, together; every other point alone."""
    if not batch:
        return [[item] for item in todo]
    from metarelabel.train import seed_batchable

    groups: dict[tuple[Any, ...], list[tuple[SweepPoint, Action]]] = {}
    units: list[list[tuple[SweepPoint, Action]]] = []
    for p, a in todo:
        if seed_batchable(p.config) is not None:
            units.append([(p, a)])
            continue
        key = (p.algo, p.assignment, a)
        if key not in groups:
            groups[key] = []
            units.append(groups[key])
        groups[key].append((p, a))
    return units


def _point_process(conn: Connection, tasks: list[dict[str, Any]]) -> None:
    """The body of a point's worker process: train ``tasks`` (one point, or the seeds of one with seed batching)
    and send their results to the sweep through ``conn``. SIGINT keeps Python's default until ``train`` installs its
    own handler (checkpoint, then stop), so a Ctrl-C during start-up ends the process as a clean ``interrupted``."""
    try:
        results = execute_points(tasks)
    except KeyboardInterrupt:
        results = [
            {"status": "interrupted", "error": "interrupted during start-up", "seconds": 0.0, "final": {}}
            for _ in tasks
        ]
    conn.send(results)
    conn.close()


def _outcome(point: SweepPoint, res: Mapping[str, Any]) -> PointOutcome:
    tb = res.get("traceback")
    return PointOutcome(
        point,
        res["status"],
        res.get("error"),
        float(res.get("seconds", 0.0)),
        dict(res["final"]),
        Path(tb) if tb else None,
    )


def _describe(o: PointOutcome) -> str:
    f = o.final
    metrics = ""
    if "AverageReturn_all_test_tasks" in f:
        metrics = f"; test return {f['AverageReturn_all_test_tasks']:.2f}"
    if "eval_test/success_last" in f:
        metrics += f", success {f['eval_test/success_last']:.0%}"
    err = f": {o.error}" if o.status == "failed" else ""
    return f"{o.status:<11} {o.point.label} ({o.seconds:.1f} s{metrics}){err}"


@dataclass
class _Worker:
    """A running point's process and the read end of the pipe its results come back through."""

    process: BaseProcess
    conn: Connection
    points: list[SweepPoint]
    started: float
    results: list[dict[str, Any]] | None = None
    eof: bool = False

    def poll(self, ready: Sequence[object]) -> bool:
        """Take what ``ready`` (from :func:`multiprocessing.connection.wait`) says about this worker; True once the
        process has ended and its results (if it sent any) are in."""
        exited = self.process.sentinel in ready
        if self.results is None and not self.eof and (self.conn in ready or exited):
            try:
                if self.conn in ready or self.conn.poll():
                    self.results = self.conn.recv()
            except (EOFError, OSError):  # the process ended without sending: it died
                self.eof = True
        if not (exited or self.eof or self.results is not None):
            return False
        self.process.join()  # it has sent its results (or died): it is ending
        self.conn.close()
        return True

    def death(self) -> str:
        code = self.process.exitcode
        if code is not None and code < 0:
            try:
                how = f"killed by {signal.Signals(-code).name}"
            except ValueError:
                how = f"killed by signal {-code}"
        else:
            how = f"exited with status {code} without a result"
        return f"worker process {self.process.pid} died ({how}); rerun the sweep to resume the point"

    def outcomes(self, stopping: bool) -> list[PointOutcome]:
        if self.results is not None:
            return [_outcome(p, r) for p, r in zip(self.points, self.results, strict=True)]
        # died without a result: during a stop that is an interruption (e.g. SIGTERM to the process group)
        status: Status = "interrupted" if stopping else "failed"
        seconds = time.perf_counter() - self.started
        return [PointOutcome(p, status, self.death(), seconds) for p in self.points]


def _run_local(
    todo: Sequence[tuple[SweepPoint, Action]],
    workers: int,
    log: Callable[[str], None],
    seed_batch: bool = False,
) -> list[PointOutcome]:
    """Run ``todo`` with at most ``workers`` points at once, each in a fresh ``spawn`` process of its own (the seeds
    of a point together with ``seed_batch``, :func:`seed_groups`).

    A process per point rather than a pool: a pool that loses a worker (``kill -9``, the OOM killer) is broken and
    fails every point it holds (``BrokenProcessPool``), healthy ones included, while a process of its own takes
    only its point with it, which is reported ``failed`` with the signal and resumed by the next rerun. The cost is
    one interpreter start (imports) per point, seconds against a run's minutes.

    SIGINT (and SIGTERM, as a batch scheduler sends it) stops the sweep: running points get SIGINT, write a
    checkpoint and stop; points not started stay untouched."""
    outcomes: list[PointOutcome] = []
    ctx = multiprocessing.get_context("spawn")
    pending = deque(seed_groups(todo, seed_batch))
    running: list[_Worker] = []
    stop: list[int] = []  # the signals received; the handlers only record them (no exception mid-bookkeeping)
    old: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda signum, frame: stop.append(signum))

    def start(unit: list[tuple[SweepPoint, Action]]) -> None:
        recv, send = ctx.Pipe(duplex=False)
        proc = ctx.Process(
            target=_point_process, args=(send, [_task(p, a) for p, a in unit]), name=f"sweep {unit[0][0].label}"
        )
        proc.start()
        send.close()  # the child holds the write end now: its death closes the pipe
        running.append(_Worker(proc, recv, [p for p, _ in unit], time.perf_counter()))

    def reap(stopping: bool) -> None:
        # a timeout, so that a recorded signal is acted on promptly
        ready = wait([w.conn for w in running] + [w.process.sentinel for w in running], timeout=0.2)
        for w in list(running):
            if w.poll(ready):
                running.remove(w)
                for o in w.outcomes(stopping):
                    outcomes.append(o)
                    log(f"[{len(outcomes)}/{len(todo)}] {_describe(o)}")

    try:
        while (pending or running) and not stop:
            while pending and len(running) < workers and not stop:
                start(pending.popleft())
            reap(stopping=False)
        if stop:
            log("interrupted: running points write a checkpoint and stop")
            outcomes.extend(PointOutcome(p, "not started") for unit in pending for p, _ in unit)
            pending.clear()
            for w in running:  # a point in train() checkpoints and stops
                if w.process.pid is not None and w.process.exitcode is None:
                    os.kill(w.process.pid, signal.SIGINT)
            while running:
                reap(stopping=True)
    finally:
        for w in running:  # only after an error of the sweep itself: stop the points as an interrupt would
            if w.process.pid is not None and w.process.exitcode is None:
                os.kill(w.process.pid, signal.SIGINT)
            w.process.join()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return outcomes


def _ray_trainable(config: dict[str, Any], tasks: Mapping[str, Mapping[str, Any]]) -> None:
    """The Ray Tune function trainable: the point ``config["point"]`` (a label, the key of ``tasks``); its outcome is
    the trial's only reported result."""
    from ray import tune

    res = execute_point(tasks[config["point"]])
    tune.report(
        {
            "status": res["status"],
            "error": res["error"] or "",
            "seconds": res["seconds"],
            "traceback": res.get("traceback") or "",
            **res["final"],
        },
    )


def _run_ray(
    plan: SweepPlan,
    todo: Sequence[tuple[SweepPoint, Action]],
    address: str,
    num_cpus: int,
    log: Callable[[str], None],
) -> list[PointOutcome]:
    try:
        import ray
        from ray import tune
    except ImportError as e:
        raise ConfigError("the ray backend needs Ray: pip install 'metarelabel[ray]'") from e

    started = False
    if not ray.is_initialized():
        if address == "local":
            ray.init(num_cpus=num_cpus, include_dashboard=False)
        else:
            ray.init(address=address)
        started = True
    try:
        tasks = {p.label: _task(p, a) for p, a in todo}
        by_label = {p.label: p for p, _ in todo}
        res = plan.spec.resources
        trainable = tune.with_resources(
            tune.with_parameters(_ray_trainable, tasks=tasks), {"cpu": res.cpus, "gpu": res.gpus}
        )
        storage = (plan.spec.root / "_ray").absolute()
        tuner = tune.Tuner(
            trainable,
            param_space={"point": tune.grid_search(list(tasks))},
            tune_config=tune.TuneConfig(
                trial_name_creator=lambda t: t.config["point"].replace(" ", "_"),
                trial_dirname_creator=lambda t: f"trial_{t.trial_id}",
            ),
            run_config=tune.RunConfig(
                name=f"sweep_{time.strftime('%Y%m%d-%H%M%S')}", storage_path=str(storage), verbose=0
            ),
        )
        grid = tuner.fit()
        outcomes: list[PointOutcome] = []
        for i in range(len(grid)):
            r = grid[i]
            point = by_label[(r.config or {})["point"]]
            m: dict[str, Any] = r.metrics or {}
            if r.error is not None or "status" not in m:
                first = str(r.error).strip().splitlines()[-1] if r.error is not None else "trial reported nothing"
                o = PointOutcome(point, "failed", f"ray trial failed: {first}")
            else:
                final = {k: float(m[k]) for k in FINAL_KEYS if k in m}
                tb = m.get("traceback") or None
                o = PointOutcome(
                    point, m["status"], m["error"] or None, float(m["seconds"]), final, Path(tb) if tb else None
                )
            outcomes.append(o)
            log(f"[{len(outcomes)}/{len(tasks)}] {_describe(o)}")
        return outcomes
    finally:
        if started:
            ray.shutdown()


def run_sweep(
    spec: SweepSpec,
    workers: int | None = None,
    backend: Literal["local", "ray"] = "local",
    address: str | None = None,
    log: Callable[[str], None] | None = None,
    seed_batch: bool | None = None,
) -> SweepSummary:
    """Run every unfinished point of a sweep; see the module docstring.

    Args:
        spec: the sweep.
        workers: parallel points on the local backend (default: the available cores); with ``address="local"``
            the CPUs of the local Ray instance (default: the available cores).
        backend: ``local`` (process pool) or ``ray`` (Ray Tune, one trial per point).
        address: the Ray cluster's address, or ``local`` to start a local Ray instance (``ray`` backend only).
        log: where progress lines go (default: stdout).
        seed_batch: train each point's seeds together (default: the spec's ``seed_batch``; local backend only).

    Returns:
        The summary; its :attr:`SweepSummary.exit_code` is nonzero if a point failed or the sweep was interrupted.

    Raises:
        ConfigError: the spec or a point's config is invalid, or a backend option is wrong; nothing has run.
    """
    if backend not in ("local", "ray"):
        raise ConfigError(f"unknown backend {backend!r}; valid: local, ray")
    if backend == "ray" and not address:
        raise ConfigError("--backend ray needs --address ADDR (a running cluster) or --address local")
    if backend == "local" and address:
        raise ConfigError("--address is only for --backend ray")
    say = log or (lambda s: print(s, flush=True))
    t0 = time.perf_counter()
    plan = plan_sweep(spec, workers=workers, backend=backend, seed_batch=seed_batch)
    outcomes = [PointOutcome(p, "skipped") for p, a in zip(plan.points, plan.actions, strict=True) if a == "skip"]
    todo = plan.todo()
    say(plan.format().splitlines()[0])
    if todo:
        batch = spec.seed_batch if seed_batch is None else seed_batch
        if backend == "local":
            outcomes += _run_local(todo, plan.workers, say, seed_batch=batch)
        else:
            if batch:
                say("seed batching is for the local backend; Ray trains one point per trial")
            assert address is not None
            outcomes += _run_ray(plan, todo, address, workers or _available_cores(), say)
    order = {p.run_dir: i for i, p in enumerate(plan.points)}
    outcomes.sort(key=lambda o: order[o.point.run_dir])
    return SweepSummary(spec.root, outcomes, time.perf_counter() - t0)
