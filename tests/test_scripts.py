"""The reproduction scripts of scripts/ run on a tiny trained run and print what their docs promise."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from metarelabel.train import train
from tests.test_config_cli import tiny_config

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("runs")
    for seed in (0, 1):
        train(tiny_config(seed=str(seed), tensorboard="false"), run_dir=root / f"s{seed}", quiet=True)
    return root


def test_reevaluate_runs_writes_a_table_per_group(tiny_runs, tmp_path, capsys):
    out = tmp_path / "t.md"
    assert _script("reevaluate_runs").main(["--num-evals", "2", "-o", str(out), "-g", "tiny", str(tiny_runs)]) == 0
    header, rule, row = out.read_text().splitlines()
    assert header.startswith("| group | seeds | test return (last)") and "test success (any trajectory)" in header
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:2] == ["tiny", "2"] and len(cells) == 2 + 2 * 3
    assert all(c.endswith("%") for c in (cells[4], cells[6]))
    assert "tiny: " in capsys.readouterr().out  # one line per run


def test_probe_goal_reaching_reports_every_radius(tiny_runs, capsys):
    assert _script("probe_goal_reaching").main([str(tiny_runs / "s0")]) == 0
    (res,) = json.loads(capsys.readouterr().out)
    assert set(res["goals"]) == {"R=0.5", "R=1.0", "R=1.5"}
    for v in res["goals"].values():
        assert 0.0 <= v["reached"] <= 1.0 and v["closest_distance"] <= v["final_distance"] + 1e-6
    assert 1 <= res["prior"]["distinct_endpoints"] <= 300


def test_profile_step_shares_sum_to_one(capsys):
    tiny = ["collect.num_initial_steps=40", "collect.meta_batch=2", "collect.batch_size=8"]
    assert _script("profile_step").main(["--preset", "fast", "--steps", "2", *tiny]) == 0
    res = json.loads(capsys.readouterr().out)
    shares = res["share_of_aten_time"]
    assert set(shares) == {"matmul", "relu_forward", "relu_backward", "copy", "reduction", "optimizer", "other"}
    assert sum(shares.values()) == pytest.approx(1.0, abs=1e-3) and shares["matmul"] > 0
    assert res["ms_per_step_in_aten_ops"] > 0


def test_profile_step_matmul_floor_replays_every_matmul_of_the_step(capsys):
    """A ``fast`` PEARL step (encoder 3 layers, policy 2 hidden + mean + log-std heads, twin Q, V, target V; 3 layers
    each) makes 45 matmul calls: forward 3 + 4 + 3 (target V) + 3 (Q) + 3 (Q at the new action) + 3 (V) = 19;
    critic backward: Q 3 weight + 3 input grads, encoder 3 weight + 2 input grads (its input needs none) = 11;
    actor backward: policy 4 weight + 3 input grads, Q at the new action 3 input grads only (detached weights),
    V 3 + 2 = 15."""
    tiny = ["collect.num_initial_steps=40", "collect.meta_batch=2", "collect.batch_size=8"]
    assert _script("profile_step").main(["--preset", "fast", "--steps", "2", "--matmul-floor", *tiny]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["matmul_calls_per_step"] == 19 + 11 + 15
    assert res["step_s_median"] > res["matmuls_alone_s_per_step_median"] > 0
    assert res["max_speedup_if_all_else_were_free"] == pytest.approx(1 / res["matmul_share_of_step"])


def test_compare_progress_sees_identical_runs_and_one_changed_cell(tiny_runs, tmp_path, capsys):
    compare = _script("compare_progress")
    src = tiny_runs / "s0" / "progress.csv"
    assert compare.main([str(tiny_runs / "s0"), str(src)]) == 0
    assert capsys.readouterr().out.startswith("identical: 2 rows")
    header, first, *rest = src.read_text().splitlines()
    cells = first.split(",")
    i = header.split(",").index("train/qf_loss")
    cells[i] = "123.0"
    changed = tmp_path / "progress.csv"
    changed.write_text("\n".join([header, ",".join(cells), *rest]) + "\n")
    assert compare.main([str(src), str(changed)]) == 1
    assert "row 0 train/qf_loss" in capsys.readouterr().out
    t = header.split(",").index("time/total_s")  # timings are ignored
    cells = first.split(",")
    cells[t] = "0.0"
    changed.write_text("\n".join([header, ",".join(cells), *rest]) + "\n")
    assert compare.main([str(src), str(changed)]) == 0


def test_baselines_claims_read_the_report_table(tmp_path, monkeypatch):
    mod = _script("baselines_claims")
    monkeypatch.setattr(mod, "OUT", tmp_path)
    (tmp_path / "cheetah").mkdir()
    from metarelabel.experiments.report import _csv

    cols = _csv([], ["algo"]).strip().split(",")  # the columns `metarelabel report` writes
    values = {
        "mql": {"return_mean": -80, "return_mean_ci_low": -90, "return_mean_ci_high": -70},
        "pearl": {"return_mean": -60, "return_mean_ci_low": -65, "return_mean_ci_high": -55},
    }
    success = {"success_mean": 0.1, "success_mean_ci_low": 0.0, "success_mean_ci_high": 0.2}
    rows = [
        ",".join(str({"group": f"algo={a}", "algo": a, "n_seeds": 2, **v, **success}.get(c, "")) for c in cols)
        for a, v in values.items()
    ]
    (tmp_path / "cheetah" / "report.csv").write_text("\n".join([",".join(cols), *rows]) + "\n")
    ret, succ = mod.claims("cheetah")
    assert ret.startswith("- mql ≥ pearl, test return: not competitive (does not hold") and "-80 vs pearl -60" in ret
    assert succ.startswith("- mql ≥ pearl, last-trajectory test success: competitive (equal means")


def test_drat_results_table_reads_each_algorithms_runs(tiny_runs, tmp_path):
    import shutil

    mod = _script("drat_results")
    root = tmp_path / "part"
    for seed in (0, 1):
        shutil.copytree(tiny_runs / f"s{seed}", root / "pearl" / f"s{seed}")
    (root / "drat" / "s0").mkdir(parents=True)  # unfinished: no eval.json
    out = tmp_path / "out"
    out.mkdir()
    lines, stats = mod._table(root, out, "dense")
    ret = [json.loads((tiny_runs / f"s{s}" / "eval.json").read_text())["summary"]["AverageReturn_all_test_tasks"]
           for s in (0, 1)]  # fmt: skip
    mean, lo, hi, n = stats["pearl"]
    assert n == 2 and mean == pytest.approx(sum(ret) / 2) and lo <= mean <= hi
    assert "drat" not in stats and any("Unfinished" in line and "drat" in line for line in lines)
    assert (out / "dense_test_return.png").is_file()
