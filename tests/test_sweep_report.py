"""Sweeps (local pool and Ray Tune) and reports, end to end on tiny runs: grid, skip/resume/restart, failures,
bootstrap CI against closed forms, grouping and refusal of mixed configs."""

from __future__ import annotations

import csv
import importlib
import json
import os
import re
import shutil
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from metarelabel.cli import main
from metarelabel.config import ConfigError, to_dict
from metarelabel.experiments.report import ReportError, write_report
from metarelabel.experiments.sweep import ERROR_FILE, expand, load_spec, parse_spec, plan_sweep, run_sweep
from metarelabel.runlock import LOCK_FILE, RunLock
from metarelabel.train import TrainingInterrupted, train
from tests.test_config_cli import TINY, tiny_config

train_mod = importlib.import_module("metarelabel.train")

OVERRIDES = {**TINY, "collect.num_iterations": "3", "num_threads": "1", "tensorboard": "false"}
AXES = {"agent.kl_lambda": [0.1, 1.0]}
POINTS = ["kl_lambda=0.1/s0", "kl_lambda=0.1/s1", "kl_lambda=1.0/s0", "kl_lambda=1.0/s1"]


def write_spec(path: Path, root: Path, axes: dict[str, list[Any]] = AXES, seeds: tuple[int, ...] = (0, 1)) -> Path:
    """A TOML spec of tiny runs (the overrides are the test suite's TINY ones, as strings)."""
    lines = ['family = "point-robot"', 'preset = "fast"', f"seeds = {list(seeds)}", f"root = {json.dumps(str(root))}"]
    lines.append("[axes]")
    lines += [f'"{k}" = {json.dumps(v)}' for k, v in axes.items()]
    lines.append("[overrides]")
    lines += [f'"{k}" = {json.dumps(v)}' for k, v in OVERRIDES.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def rows(run: Path) -> list[str]:
    """progress.csv rows without the timing columns."""
    header, *body = (run / "progress.csv").read_text().splitlines()
    keep = [i for i, c in enumerate(header.split(",")) if not c.startswith("time/")]
    return [",".join(r.split(",")[i] for i in keep) for r in body]


@pytest.fixture(scope="module")
def grid(tmp_path_factory) -> tuple[Path, Path]:
    """A finished 2x2 sweep (kl_lambda x seed) on the local backend with 2 workers: (spec, root)."""
    d = tmp_path_factory.mktemp("grid")
    spec = write_spec(d / "spec.toml", d / "runs")
    lines: list[str] = []
    summary = run_sweep(load_spec(spec), workers=2, log=lines.append)
    assert summary.counts()["done"] == 4 and summary.exit_code == 0, summary.format()
    return spec, d / "runs"


# --------------------------------------------------------------------------------------------------- local sweep


def test_grid_runs_every_point_into_a_readable_run_dir(grid, capsys):
    spec, root = grid
    for name in POINTS:
        run = root / "pearl" / name
        cfg = json.loads((run / "config.json").read_text())
        assert cfg["agent"]["kl_lambda"] == float(name.split("=")[1].split("/")[0])
        assert cfg["seed"] == int(name[-1]) and cfg["num_threads"] == 1 and cfg["progress_bar"] is False
        assert len(rows(run)) == 3 and (run / "eval.json").is_file() and not (run / ERROR_FILE).exists()
    # seeds differ, axis values differ: four distinct runs
    assert len({tuple(rows(root / "pearl" / n)) for n in POINTS}) == 4
    # a rerun of a finished sweep trains nothing
    assert main(["sweep", str(spec), "--workers", "2"]) == 0
    assert "0 done, 4 skipped, 0 resumed, 0 failed" in capsys.readouterr().out
    assert main(["sweep", str(spec), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert out.count("  skip ") == 4 and str(root / "pearl" / "kl_lambda=1.0" / "s1") in out


def test_rerun_after_interruption_resumes_restarts_skips_and_reports_a_failure(grid, tmp_path, monkeypatch, capsys):
    """Four points in four states; one sweep rerun resumes, restarts, skips, and survives a failing point."""
    _, ref_root = grid
    root = tmp_path / "runs"
    shutil.copytree(ref_root, root)
    spec_path = write_spec(tmp_path / "spec.toml", root)
    spec = load_spec(spec_path)
    points = {str(p.run_dir.relative_to(root / "pearl")): p for p in expand(spec)}
    # (a) interrupted: SIGINT in iteration 1 (of 3), between its gradient steps 2 and 3 -> checkpoint, no eval.json
    a = root / "pearl" / POINTS[0]
    shutil.rmtree(a)
    real_step, calls = train_mod.Trainer.train_step, {"n": 0}

    def step_then_signal(self):
        real_step(self)
        calls["n"] += 1
        if calls["n"] == 5:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(train_mod.Trainer, "train_step", step_then_signal)
    with pytest.raises(TrainingInterrupted):
        train(points[POINTS[0]].config, run_dir=a, quiet=True)
    monkeypatch.setattr(train_mod.Trainer, "train_step", real_step)
    assert len(rows(a)) == 1 and (a / "checkpoints" / "last.pt").is_file() and not (a / "eval.json").exists()
    # (b) died before its first checkpoint: a partial progress.csv, no checkpoint -> starts afresh
    b = root / "pearl" / POINTS[1]
    shutil.rmtree(b / "checkpoints")
    (b / "eval.json").unlink()
    header, first, *_ = (b / "progress.csv").read_text().splitlines(keepends=True)
    (b / "progress.csv").write_text(header + first + first[:20])
    # (c) a corrupted checkpoint: resuming fails
    c = root / "pearl" / POINTS[2]
    (c / "eval.json").unlink()
    (c / "checkpoints" / "last.pt").write_bytes(b"not a checkpoint")
    # (d) finished: skipped
    assert plan_sweep(spec, workers=2).actions == ["resume", "run", "resume", "skip"]

    assert main(["sweep", str(spec_path), "--workers", "2"]) == 1
    out = capsys.readouterr().out
    assert "1 done, 1 skipped, 1 resumed, 1 failed" in out
    assert "FAILED pearl kl_lambda=1.0 s0: CheckpointError" in out and str(c / ERROR_FILE) in out
    error = (c / ERROR_FILE).read_text()
    assert "Traceback" in error and "CheckpointError" in error
    for name in POINTS[:2]:  # the resumed and the restarted point end as the uninterrupted runs did
        assert rows(root / "pearl" / name) == rows(ref_root / "pearl" / name)
        summary = json.loads((root / "pearl" / name / "eval.json").read_text())["summary"]
        assert summary == json.loads((ref_root / "pearl" / name / "eval.json").read_text())["summary"]
    assert not (c / "eval.json").exists()
    assert (root / "pearl" / POINTS[3] / "eval.json").stat().st_mtime == (
        (ref_root / "pearl" / POINTS[3] / "eval.json").stat().st_mtime
    )


def when_training(run_dir: Path, act: Callable[[int], None]) -> threading.Thread:
    """A thread that waits until a sweep worker owns ``run_dir`` (its pid in ``run.lock``), then calls ``act(pid)``."""

    def watch() -> None:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            try:
                pid = json.loads((run_dir / LOCK_FILE).read_text())["pid"]
            except (OSError, ValueError, KeyError):  # not there yet, or being written
                time.sleep(0.01)
                continue
            if pid != os.getpid():
                act(pid)
                return
            time.sleep(0.01)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def cited_files(summary: str) -> list[Path]:
    return [Path(m) for m in re.findall(r"\(traceback: (.*?)\)$", summary, flags=re.M)]


def test_a_killed_worker_fails_its_point_only(tmp_path, capsys):
    """kill -9 of one worker of a 2-worker sweep fails that point only (with the signal): the other point finishes,
    a point whose directory another process holds fails without writing into it, the summary cites no error.txt
    that does not exist, and a rerun finishes what failed."""
    root = tmp_path / "runs"
    spec = write_spec(tmp_path / "spec.toml", root, axes={}, seeds=(0, 1, 2))
    victim, healthy, busy = (root / "pearl" / f"s{s}" for s in (0, 1, 2))
    busy.mkdir(parents=True)
    killed: list[int] = []
    with RunLock.acquire(busy):  # this process owns s2's directory
        watcher = when_training(victim, lambda pid: (os.kill(pid, signal.SIGKILL), killed.append(pid)))
        assert main(["sweep", str(spec), "--workers", "2"]) == 1
        watcher.join(timeout=5)
    out = capsys.readouterr().out
    summary = out[out.index(f"sweep {root}:") :]
    assert killed, "the worker of s0 was never seen"
    assert "3 points: 1 done, 0 skipped, 0 resumed, 2 failed" in summary, out
    assert f"FAILED pearl s0: worker process {killed[0]} died (killed by SIGKILL)" in summary
    assert f"FAILED pearl s2: RunDirBusy: run directory {busy} is in use by pid {os.getpid()}" in summary
    assert "FAILED pearl s1" not in summary
    assert (healthy / "eval.json").is_file() and len(rows(healthy)) == 3
    assert all(f.is_file() for f in cited_files(summary)), summary
    assert not (busy / ERROR_FILE).exists() and sorted(p.name for p in busy.iterdir()) == [LOCK_FILE]
    # the rerun trains the two failed points and skips the finished one
    assert main(["sweep", str(spec), "--workers", "2"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"3 points: [12] done, 1 skipped, [01] resumed, 0 failed", out), out
    for d in (victim, busy):
        assert (d / "eval.json").is_file() and len(rows(d)) == 3


def test_sigint_stops_a_local_sweep_with_its_running_point_checkpointed(tmp_path):
    """SIGINT to the sweep reaches its running worker; points not started stay untouched; status 130."""
    root = tmp_path / "runs"
    spec = load_spec(write_spec(tmp_path / "spec.toml", root, axes={}, seeds=(0, 1)))
    when_training(root / "pearl" / "s0", lambda pid: os.kill(os.getpid(), signal.SIGINT))
    handler = signal.getsignal(signal.SIGINT)
    lines: list[str] = []
    summary = run_sweep(spec, workers=1, log=lines.append)
    assert summary.exit_code == 130 and summary.counts()["not started"] == 1, summary.format()
    assert [o.status for o in summary.outcomes] == ["interrupted", "not started"], summary.format()
    assert "interrupted: run the same command again to resume" in summary.format()
    assert not (root / "pearl" / "s1").exists()
    assert signal.getsignal(signal.SIGINT) is handler  # the sweep's own handler is gone


def test_whole_spec_is_validated_before_anything_runs(tmp_path, capsys):
    root = tmp_path / "runs"
    bad = write_spec(tmp_path / "bad.toml", root, axes={"agent.kl_lambda": [0.1, -1.0]})
    assert main(["sweep", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "point pearl kl_lambda=-1.0 s0: agent.kl_lambda: must be >= 0" in err and not root.exists()

    def check(data: dict[str, Any], match: str) -> None:
        with pytest.raises(ConfigError, match=match):
            plan_sweep(parse_spec({"root": str(root), **data}))

    check({"sedes": [0]}, "did you mean 'seeds'")
    check({"seeds": [0, 0]}, "duplicates")
    check({"axes": {"seed": [0, 1]}}, "use seeds")
    check({"axes": {"agent": {"kl_lamda": [1.0]}}}, "did you mean 'agent.kl_lambda'")
    check({"axes": {"agent.kl_lambda": []}}, "non-empty list")
    check({"axes": {"agent.kl_lambda": [1]}, "overrides": {"agent.kl_lambda": 2}}, "both an axis and an override")
    check({"axes": {"agent.encoder_hidden": [[16], "16"]}}, "same run directory")
    check({"algos": ["pearl", "maml"]}, "unknown algo 'maml'")
    check({"resources": {"cpus": 0}}, "resources.cpus")
    assert not root.exists()
    with pytest.raises(ConfigError, match="needs --address"):
        run_sweep(parse_spec({"root": str(root)}), backend="ray")
    # a run dir of another experiment is never overwritten
    other = root / "pearl" / "s0"
    other.mkdir(parents=True)
    (other / "config.json").write_text(json.dumps(to_dict(tiny_config(**{"agent.kl_lambda": "3.0"}))))
    spec = parse_spec({"root": str(root), "overrides": dict(OVERRIDES)})
    with pytest.raises(ConfigError, match=r"holds a run of another config \(differs in agent.kl_lambda"):
        plan_sweep(spec)


def test_threads_per_worker_share_the_cores(tmp_path):
    spec = parse_spec({"root": str(tmp_path), "seeds": [0, 1, 2, 3], "axes": {"agent.kl_lambda": [0.1, 1.0]}})
    plan = plan_sweep(spec, workers=2, cores=8)
    assert (plan.workers, plan.num_threads) == (2, 4)
    assert {p.config.num_threads for p in plan.points} == {4} and not any(p.config.progress_bar for p in plan.points)
    assert (plan_sweep(spec, cores=4).workers, plan_sweep(spec, cores=4).num_threads) == (4, 1)
    assert plan_sweep(spec, workers=16, cores=16).num_threads == 2  # 8 points: 8 active workers
    assert plan_sweep(spec, workers=3, backend="ray", cores=16).num_threads == 1  # resources.cpus
    pinned = parse_spec({"root": str(tmp_path), "overrides": {"num_threads": 3}})
    assert plan_sweep(pinned, workers=1, cores=16).points[0].config.num_threads == 3


# --------------------------------------------------------------------------------------------------- Ray backend


def test_ray_backend_on_a_local_ray_instance(grid, tmp_path):
    """One point through Ray Tune (ray.init(num_cpus=2)): the same run as the local backend's."""
    import ray

    _, ref_root = grid
    spec = parse_spec({"root": str(tmp_path / "runs"), "overrides": {**OVERRIDES, "agent.kl_lambda": 0.1}})
    lines: list[str] = []
    summary = run_sweep(spec, workers=2, backend="ray", address="local", log=lines.append)
    assert summary.counts()["done"] == 1 and summary.exit_code == 0, "\n".join(lines)
    assert not ray.is_initialized()  # the instance it started is stopped
    run = tmp_path / "runs" / "pearl" / "s0"
    assert rows(run) == rows(ref_root / "pearl" / POINTS[0])
    assert (tmp_path / "runs" / "_ray").is_dir()
    # finished points are skipped without starting Ray
    again = run_sweep(spec, backend="ray", address="127.0.0.1:1", log=lines.append)
    assert again.counts()["skipped"] == 1


# --------------------------------------------------------------------------------------------------- report


def test_report_of_the_grid(grid, tmp_path, capsys):
    _, root = grid
    out = tmp_path / "report"
    assert main(["report", str(root), "-o", str(out)]) == 0
    assert "| kl_lambda=0.1 | 2 |" in capsys.readouterr().out
    with open(out / "report.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert [r["group"] for r in table] == ["kl_lambda=0.1", "kl_lambda=1.0"]
    for r, kl in zip(table, ("0.1", "1.0"), strict=True):
        assert r["agent.kl_lambda"] == kl and r["n_seeds"] == "2" and r["seeds"] == "0 1"
        finals = [
            json.loads((root / "pearl" / f"kl_lambda={kl}" / f"s{s}" / "eval.json").read_text())["summary"]
            for s in (0, 1)
        ]
        ret = np.array([f["AverageReturn_all_test_tasks"] for f in finals])
        # two seeds a, b: a resample's mean (and IQM, which trims nothing) is a, (a+b)/2 or b with probabilities
        # 1/4, 1/2, 1/4, so the 95% percentile interval is exactly [min, max]
        for agg in ("mean", "iqm"):
            got = [float(r[f"return_{agg}{k}"]) for k in ("", "_ci_low", "_ci_high")]
            assert got == pytest.approx([ret.mean(), ret.min(), ret.max()], abs=1e-12)
        assert float(r["success_mean"]) == np.mean([f["eval_test/success_last"] for f in finals])
    md = (out / "report.md").read_text()
    assert "which differ in: `agent.kl_lambda`" in md and "![test return](curve_test_return.png)" in md
    for name in ("curve_test_return.png", "curve_test_success.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"


def fake_run(path: Path, seed: int, ret: float, success: float, **overrides: str) -> Path:
    """A finished run's files without training (config.json, progress.csv, eval.json)."""
    path.mkdir(parents=True)
    cfg = to_dict(tiny_config(seed=str(seed), **overrides))
    (path / "config.json").write_text(json.dumps(cfg))
    cols = "Iteration,Number of env steps total,AverageReturn_all_test_tasks,eval_test/success_last"
    (path / "progress.csv").write_text(f"{cols}\n0,100,{ret - 1},0.0\n1,200,{ret},{success}\n")
    summary = {"AverageReturn_all_test_tasks": ret, "eval_test/success_last": success}
    (path / "eval.json").write_text(json.dumps({"summary": summary}))
    return path


def test_report_groups_by_config_minus_seed_and_refuses_unnamed_differences(tmp_path, capsys):
    runs = tmp_path / "runs"
    for kl in ("0.1", "1.0"):
        for it in ("2", "4"):
            for seed in (0, 1, 2):
                # num_threads and device differ between seeds: they do not define an experiment
                extra = {"num_threads": str(seed + 1), "device": "cpu" if seed else "auto"}
                ret = float(kl) * 10 + int(it) + seed
                fake_run(
                    runs / f"kl{kl}_it{it}_s{seed}",
                    seed,
                    ret,
                    seed / 2,
                    **{"agent.kl_lambda": kl, "collect.num_iterations": it, **extra},
                )
    res = write_report([runs], tmp_path / "all", figures=False)
    assert res.label_keys == ["agent.kl_lambda", "collect.num_iterations"]
    labels = [g.label for g in res.groups]
    assert labels == [
        "kl_lambda=0.1, num_iterations=2",
        "kl_lambda=0.1, num_iterations=4",
        "kl_lambda=1.0, num_iterations=2",
        "kl_lambda=1.0, num_iterations=4",
    ]
    for g in res.groups:
        assert g.seeds == [0, 1, 2]
        assert g.stats["return"]["mean"][0] == pytest.approx(np.mean([r.final["return"] for r in g.runs]))
        assert g.stats["return"]["iqm"][0] == g.stats["return"]["mean"][0]  # 3 seeds: the IQM trims nothing
        assert g.stats["success"]["mean"][0] == pytest.approx(0.5)
    # naming only one of the two differing keys is refused, with the other named
    out = tmp_path / "refused"
    assert main(["report", str(runs), "-o", str(out), "--group-by", "kl_lambda"]) == 2
    err = capsys.readouterr().err
    assert "collect.num_iterations (2, 4)" in err and "kl_lambda (" not in err and not out.exists()
    # naming both is what the default does
    both = write_report([runs], tmp_path / "both", group_by=["kl_lambda", "collect.num_iterations"], figures=False)
    assert [g.label for g in both.groups] == labels
    # runs that differ only in the named key: fine, and the figures are drawn per group
    same_it = sorted(runs.glob("kl*_it2_s*"))
    assert main(["report", *map(str, same_it), "-o", str(tmp_path / "it2"), "--group-by", "agent.kl_lambda"]) == 0
    md = (tmp_path / "it2" / "report.md").read_text()
    assert "| kl_lambda=0.1 | 3 |" in md and "| kl_lambda=1.0 | 3 |" in md
    assert (tmp_path / "it2" / "curve_test_success.png").is_file()
    # one group: labelled by algorithm and family
    one = write_report(sorted(runs.glob("kl0.1_it2_s*")), tmp_path / "one", figures=False)
    assert [g.label for g in one.groups] == ["pearl / point-robot"] and one.label_keys == []
    with pytest.raises(ReportError, match="no such config key"):
        write_report([runs], tmp_path / "x", group_by=["kl_lamda"], figures=False)
    with pytest.raises(ReportError, match="same seed"):
        dup = fake_run(tmp_path / "dup", 0, 1.0, 0.0, **{"agent.kl_lambda": "0.1", "collect.num_iterations": "2"})
        write_report([runs / "kl0.1_it2_s0", dup], tmp_path / "x", figures=False)
    (dup / "eval.json").unlink()
    with pytest.raises(ReportError, match="no eval.json"):
        write_report([dup], tmp_path / "x", figures=False)


def test_group_by_algorithm_needs_no_method_specific_keys(tmp_path, capsys):
    """A method's own settings (absent from the other methods' configs) are determined by the algorithm: grouping
    by ``algo`` must not ask for them; a setting that differs inside one algorithm's runs still must be named."""
    runs = tmp_path / "runs"

    def run(name: str, seed: int, algo: str, relabel: dict) -> None:
        p = fake_run(runs / name, seed, float(seed), 0.0)
        cfg = json.loads((p / "config.json").read_text())
        cfg["algo"], cfg["relabel"] = algo, relabel
        (p / "config.json").write_text(json.dumps(cfg))

    for seed in (0, 1):
        run(f"pearl_s{seed}", seed, "pearl", {})
        run(f"ser_s{seed}", seed, "htr-ser", {"k": 0.3})
        run(f"drat_s{seed}", seed, "drat", {"sigma": 0.5, "mix_ratio": 0.25})
    res = write_report([runs], tmp_path / "by_algo", group_by=["algo"], figures=False)
    assert sorted(g.label for g in res.groups) == ["algo=drat", "algo=htr-ser", "algo=pearl"]
    assert all(g.seeds == [0, 1] for g in res.groups)
    # without --group-by the groups are the same, and their labels name the algorithm only (the method-specific
    # keys that differ with it are in label_keys, for the table's columns)
    default = write_report([runs], tmp_path / "default", figures=False)
    assert [g.label for g in default.groups] == [g.label for g in res.groups]
    assert "relabel.k" in default.label_keys and "relabel.sigma" in default.label_keys
    run("ser_k05_s2", 2, "htr-ser", {"k": 0.5})
    labels = sorted(g.label for g in write_report([runs], tmp_path / "k", figures=False).groups)
    assert labels == ["algo=drat", "algo=htr-ser, k=0.3", "algo=htr-ser, k=0.5", "algo=pearl"]
    out = tmp_path / "refused"
    assert main(["report", str(runs), "-o", str(out), "--group-by", "algo"]) == 2
    err = capsys.readouterr().err
    assert "relabel.k (" in err and "relabel.sigma" not in err and not out.exists()
    both = write_report([runs], tmp_path / "both", group_by=["algo", "relabel.k"], figures=False)
    assert len(both.groups) == 4
