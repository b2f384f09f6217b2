"""The reproduction scripts of scripts/ run on a tiny trained run and print what their docs promise."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from metarelabel.envs import make_family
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


def test_drat_results_writes_only_the_parts_asked_for(tmp_path, monkeypatch, capsys):
    mod = _script("drat_results")
    monkeypatch.chdir(tmp_path)  # no runs here: every part asked for is "Not run"
    mod.main(["--parts", "reacher3d-r035", "-o", str(tmp_path / "page.md")])
    page = (tmp_path / "page.md").read_text()
    assert "success radius 0.35" in page and "Not run (`runs/drat/reacher3d-r035` does not exist)" in page
    assert "Hopper-Params" not in page and "Point-Robot-Params" not in page
    with pytest.raises(SystemExit):
        mod.main(["--parts", "no-such-part"])
    assert set(mod.CLAIMS) == set(mod.PARTS)


def _fake_run(run: Path, iters: int, last: float, any_: float, ret: float) -> None:
    """A finished run as the HTR MuJoCo page reads it: its budget (``config.json``) and final summary."""
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"collect": {"num_iterations": iters}}))
    summary = {"eval_test/success_last": last, "eval_test/success_any": any_, "AverageReturn_all_test_tasks": ret}
    (run / "eval.json").write_text(json.dumps({"summary": summary}))


def test_htr_mujoco_results_table_and_verdicts_from_fabricated_runs(tmp_path):
    """Two seeds per group: the mean is their average and the 95% percentile-bootstrap CI of the mean is [min, max]
    (a quarter of the resamples draw the smaller seed twice, a quarter the larger one twice). Hand values:
    PEARL-sparse last [0, 0], any [0, 0], return -2 [-3, -1]; oracle last 30% [20%, 40%], any 60% [50%, 70%],
    return 6 [5, 7]; HTR-SER last 15% [5%, 25%]; HTR-EC last 35% [25%, 45%], any 20% [10%, 30%], return 3 [2, 4].
    HTR-EC is the better variant (35% > 15%). Against PEARL-sparse its lower bounds (25%, 10%, 2) lie above
    PEARL's upper bounds (0, 0, -1): holds, three times. Against the oracle: last 35% in [20%, 40%] holds; its
    upper bounds of any 30% < 50% and of return 4 < 5: below. HTR-SER: 5% > 0 holds; 15% outside [20%, 40%], 25% > 20%:
    overlapping, not resolved. The ant part has no runs: "Not run"."""
    mod = _script("htr_mujoco_results")
    runs = tmp_path / "runs"
    root = runs / "wheeled-goal-it3"
    values = {  # group dir -> per seed (last-trajectory success, any-trajectory success, return)
        "main/pearl": [(0.0, 0.0, -1.0), (0.0, 0.0, -3.0)],
        "oracle/pearl": [(0.2, 0.5, 5.0), (0.4, 0.7, 7.0)],
        "k03/htr-ser": [(0.05, 0.2, 1.0), (0.25, 0.4, 3.0)],
        "k03/htr-ec": [(0.25, 0.1, 2.0), (0.45, 0.3, 4.0)],
    }
    for sub, seeds in values.items():
        for seed, v in enumerate(seeds):
            _fake_run(root / sub / f"s{seed}", 3, *v)
    (root / "k03" / "htr-ec" / "s2").mkdir()  # unfinished: no eval.json
    out = tmp_path / "out" / "htr-mujoco.md"
    assert mod.main(["--runs", str(runs), "--wheeled-iters", "3", "--ant-iters", "3", "-o", str(out)]) == 0
    text = out.read_text()
    wheeled, ant = text.split("## Sparse wheeled robot")[1].split("## Sparse ant")
    assert "Budget: 3 iterations per run" in wheeled
    rows = {r.split("|")[1].strip(): [c.strip() for c in r.strip("|").split("|")] for r in wheeled.splitlines()
            if r.startswith("| ") and not r.startswith("| method")}  # fmt: skip
    assert rows["PEARL-sparse"][1:8] == ["2", "-2", "[-3, -1]", "0.0%", "[0.0%, 0.0%]", "0.0%",
                                         "[0.0%, 0.0%]"]  # fmt: skip
    assert rows["oracle"][1:8] == ["2", "6", "[5, 7]", "30.0%", "[20.0%, 40.0%]", "60.0%",
                                   "[50.0%, 70.0%]"]  # fmt: skip
    assert rows["HTR-SER"][3:6] == ["[1, 3]", "15.0%", "[5.0%, 25.0%]"]
    assert rows["HTR-EC"][1:8] == ["2", "3", "[2, 4]", "35.0%", "[25.0%, 45.0%]", "20.0%",
                                   "[10.0%, 30.0%]"]  # fmt: skip
    assert str(root / "k03" / "htr-ec" / "s1") in rows["HTR-EC"][8]
    assert "Unfinished" in wheeled and str(root / "k03" / "htr-ec" / "s2") in wheeled
    assert "Better HTR variant at this budget: **HTR-EC**" in wheeled
    claims = wheeled.split("### The paper's claims at this budget")[1]
    vs_pearl, vs_oracle = claims.split("close to the oracle** (")
    assert vs_pearl.count("holds (CIs disjoint)") == 3
    assert "last-trajectory success: holds (HTR's mean inside the oracle's CI); HTR-EC 35.0% vs oracle 30.0%" in claims
    assert "any-trajectory success: does not hold (HTR below the oracle" in vs_oracle
    assert "sparse test return (also counts the control cost: not a verdict on reaching the goal): does not hold (HTR" \
           " below the oracle" in vs_oracle  # fmt: skip
    assert "HTR-SER (the other variant), last-trajectory success: > PEARL-sparse: holds (CIs disjoint); close to the" \
           " oracle: not resolved (CIs overlap, HTR's mean outside the oracle's CI)." in claims  # fmt: skip
    assert "Not run" in ant and "| method" not in ant
    assert "Not run" not in wheeled


def test_htr_mujoco_close_to_the_oracle_and_nothing_learned():
    """The branches the fabricated page does not reach: HTR's interval wholly above the oracle's; a single seed;
    success 0 on every seed of both groups (no claim is tested); a return of 0 is an ordinary value."""
    mod = _script("htr_mujoco_results")
    assert mod.close_to((0.6, 0.5, 0.7, 2), (0.3, 0.2, 0.4, 2), "success_last").startswith("exceeded")
    assert mod.close_to((0.3, float("nan"), float("nan"), 1), (0.3, 0.2, 0.4, 2), "success_last").startswith(
        "not resolved (a single seed"
    )
    zero = (0.0, 0.0, 0.0, 2)
    assert mod.close_to(zero, zero, "success_any").startswith("not tested")
    assert mod.above(zero, zero, "success_last").startswith("not tested")
    assert mod.above(zero, zero, "return").startswith("equal means")
    assert mod.above((0.1, 0.05, 0.15, 2), zero, "success_last") == "holds (CIs disjoint)"
    # only one HTR variant ran (HTR_ALGOS): no "better variant" is claimed, and no "other variant" line
    one = {name: zero for name in ("success_last", "success_any", "return")}
    only_ser = mod.claims({"HTR-SER": one, "PEARL-sparse": one})
    assert only_ser[0] == "Only **HTR-SER** of the HTR variants was run (`HTR_ALGOS`)."
    assert not any("Better" in x or "other variant" in x for x in only_ser)


def test_budget_root_falls_back_to_the_largest_budget_run(tmp_path):
    """A budget not run falls back to the largest one by number (12 > 5, though "it5" sorts after "it12"; a
    non-numeric suffix is no budget), the preset's own root ranks above every reduced one, a budget that was run is
    taken as asked, and a base without runs keeps the asked path (which is "Not run")."""
    from metarelabel.experiments.naming import budget_root

    for name in ("wheeled-goal-it5", "wheeled-goal-it12", "wheeled-goal-itx", "hopper-it3", "hopper-it10"):
        (tmp_path / name).mkdir()
    assert budget_root(tmp_path / "wheeled-goal", 20) == tmp_path / "wheeled-goal-it12"
    assert budget_root(tmp_path / "wheeled-goal", 5) == tmp_path / "wheeled-goal-it5"
    assert budget_root(tmp_path / "wheeled-goal", None) == tmp_path / "wheeled-goal-it12"
    assert budget_root(tmp_path / "ant", 20) == tmp_path / "ant-it20"
    assert budget_root(tmp_path / "ant", None) == tmp_path / "ant"
    assert budget_root(tmp_path / "hopper", 7) == tmp_path / "hopper-it10"
    (tmp_path / "hopper").mkdir()
    assert budget_root(tmp_path / "hopper", 7) == tmp_path / "hopper"
    assert budget_root(tmp_path / "hopper", 3) == tmp_path / "hopper-it3"
    (tmp_path / "odd[1]-it4").mkdir()
    assert budget_root(tmp_path / "odd[1]", 9) == tmp_path / "odd[1]-it4"


def _fake_probe_run(run: Path, returns: list[float], q: list[float], rho_d: list[float], final: float) -> None:
    """A finished hopper probe run: its progress.csv (test return on some iterations only) and eval.json."""
    run.mkdir(parents=True)
    rows = ["Iteration,AverageReturn_all_test_tasks,train/q_mean,relabel/rho_d_mean,relabel/rho_pi_mean"]
    rows += [f"{i},{r},{qq},{d},{0.5 + i}" for i, (r, qq, d) in enumerate(zip(returns, q, rho_d, strict=True))]
    (run / "progress.csv").write_text("\n".join(rows) + "\n")
    (run / "eval.json").write_text(json.dumps({"summary": {"AverageReturn_all_test_tasks": final}}))


def test_probe_drat_hopper_table_by_hand(tmp_path, monkeypatch):
    """Per variant: the mean over the finished seeds of the final return (from eval.json), the peak (over the
    evaluated iterations and the final one), the last q_mean, and the run means of rho_d and rho_pi (blank cells
    skipped); a variant without runs says "not run"; finished runs are not trained again, and a failed one fails."""
    mod = _script("probe_drat_hopper")
    _fake_probe_run(tmp_path / "drat-s0", [10.0, "", 30.0], [1.0, 2.0, 4.0], [0.5, 0.25, ""], 20.0)
    _fake_probe_run(tmp_path / "drat-s1", [50.0, "", 5.0], [3.0, 3.0, 6.0], [1.0, 1.0, 1.0], 60.0)
    (tmp_path / "drat-s2").mkdir()  # unfinished
    _, _, drat, ist = mod.table(tmp_path, ["drat", "ist"], [0, 1, 2])
    cells = [c.strip() for c in drat.strip("|").split("|")]
    # peaks 30 and 60; q 4 and 6; rho_d means 0.375 and 1; rho_pi means 1.5 and 1.5
    assert cells[1:] == ["2", "40.0 (20.0 / 60.0)", "45.0", "5.0", "0.69", "1.50"]
    assert "not run" in ist
    calls = []
    monkeypatch.setattr(mod.subprocess, "run", lambda cmd, **kw: calls.append(cmd) or SimpleNamespace(returncode=3))
    assert mod.main(["--variants", "drat", "drat-heads", "--seeds", "0", "--runs", str(tmp_path)]) == 1
    (cmd,) = calls  # drat-s0 is finished
    assert cmd[cmd.index("--algo") + 1] == "drat" and cmd[-2:] == [
        "relabel.dynamics_ratio=heads",
        "relabel.rho_d_max=1",
    ]
    assert cmd[cmd.index("--run-dir") + 1] == str(tmp_path / "drat-heads-s0")
    assert cmd[cmd.index("--family") + 1] == "hopper-params"
    calls.clear()  # another family, and an override for every run before the variant's own
    argv = ["--variants", "drat-heads", "--seeds", "1", "--runs", str(tmp_path), "--family", "reacher3d-goal-params"]
    assert mod.main([*argv, "--set", 'env.params={"success_radius": 0.35}', "--set", "eval.every=3"]) == 1
    (cmd,) = calls
    assert cmd[cmd.index("--family") + 1] == "reacher3d-goal-params"
    assert cmd[-4:] == ['env.params={"success_radius": 0.35}', "eval.every=3", *cmd[-2:]]
    assert cmd[-2:] == ["relabel.dynamics_ratio=heads", "relabel.rho_d_max=1"]
    with pytest.raises(SystemExit):
        mod.main([*argv, "--set", "no-equals-sign"])


def test_probe_random_exploration_shares_by_hand(capsys):
    """point-robot (goals at distance 1, at most 0.1 * sqrt(2) per step): a radius of 3 is met by the first step of
    every episode, one of 1e-6 by none; the shares grow with the radius; no episode gets closer than the 20 steps
    can carry it (1 - 20 * 0.1 * sqrt(2) < 0, so only >= 0 is checked) nor further than 1 + 0.1 * sqrt(2)."""
    _script("probe_random_exploration").main(
        ["--family", "point-robot", "--radii", "1e-6", "0.2", "0.5", "3", "--episodes", "2"]
    )
    res = json.loads(capsys.readouterr().out)
    shares = [res["radii"][k] for k in ("1e-06", "0.2", "0.5", "3.0")]
    assert shares[0] == 0.0 and shares[-1] == 1.0
    assert shares == sorted(shares)
    assert res["n_episodes"] == 2 * len(make_family("point-robot").sample_tasks(np.random.default_rng(0)).train)
    q = res["closest_distance_quantiles_0_10_50_90"]
    assert 0.0 <= q[0] <= q[-1] <= 1.0 + 0.1 * 2**0.5 + 1e-9
    with pytest.raises(SystemExit):
        _script("probe_random_exploration").main(["--family", "point-robot", "--radii", "0"])


def test_probe_goal_endpoints_matches_the_prior_trajectories(tiny_runs, capsys):
    """On the point robot (never terminates, the goal is the position) the endpoints are the last states of
    ``exploration.prior_trajectories`` under the same seed, which draws the same latents and actions."""
    from metarelabel.api import load_run
    from metarelabel.exploration import prior_trajectories

    _script("probe_goal_endpoints").main([str(tiny_runs / "s0"), "--n", "12"])
    (res,) = json.loads(capsys.readouterr().out)
    run = load_run(tiny_runs / "s0")
    end = prior_trajectories(run, n=12, seed=0)[:, -1, :2].astype(np.float64)
    np.testing.assert_allclose(res["endpoint_mean"], end.mean(0), atol=1e-4)
    assert res["endpoint_spread"] == pytest.approx(np.linalg.norm(end - end.mean(0), axis=-1).mean(), abs=1e-5)
    tasks = run.split.test[np.arange(12) % len(run.split.test)]
    assert res["distance_to_own_goal"] == pytest.approx(np.linalg.norm(end - tasks, axis=-1).mean(), abs=1e-5)
    assert res["travelled"] <= run.family.horizon * run.family.max_action * 2**0.5 + 1e-6
    assert 0.0 <= res["success_share"] <= 1.0 and res["episodes"] == 12


def test_mier_results_tables_from_fabricated_runs(tiny_runs, tmp_path, capsys):
    root = tmp_path / "runs"
    finals = {"mier": (-50.0, -70.0), "pearl": (-90.0,)}
    for algo, vals in finals.items():
        for seed, v in enumerate(vals):
            d = root / "cheetah-vel-ood" / algo / f"s{seed}"
            shutil.copytree(tiny_runs / "s0", d)
            # test goals of different norms: the zero-action return tells them apart
            tasks = dict(np.load(d / "tasks.npz"))
            np.savez(d / "tasks.npz", **{**tasks, "test": np.array([[0.5, 0.0], [0.0, 1.5]])})
            ev = json.loads((d / "eval.json").read_text())
            ev["summary"].update(AverageReturn_all_test_tasks=v, AverageReturn_all_train_tasks=v / 10)
            (d / "eval.json").write_text(json.dumps(ev))
            (d / "progress.csv").write_text(  # evaluations at 4 of 6 iterations
                "Number of env steps total,AverageReturn_all_test_tasks,AverageReturn_all_train_tasks\n"
                "10,-10,-1\n20,,\n30,-20,-2\n40,-30,-3\n50,,\n60,-40,-4\n"
            )
    # [tasks, epochs] returns, one task of the run's two: the table reads epoch 0, the last and the best
    ood = root / "cheetah-vel-ood"
    (ood / "mier/s0/extrapolation_off_policy.json").write_text(json.dumps({"returns": [[-15, -6, -4]]}))
    (ood / "mier/s1/extrapolation_off_policy.json").write_text(json.dumps({"returns": [[-30, -30, -20]]}))
    (ood / "mier/s0/extrapolation_none.json").write_text(json.dumps({"returns": [[-15, -17, -19]]}))
    (ood / "pearl/s0/extrapolation_baseline.json").write_text(json.dumps({"returns": [[-50]]}))
    out = tmp_path / "mier"
    assert _script("mier_results").main([str(root), str(out)]) == 0
    text = (tmp_path / "mier.md").read_text()
    assert text.strip() == capsys.readouterr().out.strip()
    assert all((out / f).stat().st_size > 0 for f in ("cheetah-vel-ood.png", "extrapolation-cheetah-vel-ood.png"))
    assert "![cheetah-vel-ood extrapolation](mier/extrapolation-cheetah-vel-ood.png)" in text
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines() if line.startswith("| ")]
    rows = {tuple(c[:2]): c[2:] for c in cells}
    # zero actions on the point robot: it stays at the origin, so each step's reward is minus the goal's norm
    run = root / "cheetah-vel-ood/mier/s0"
    fam = make_family("point-robot")
    tasks = np.load(run / "tasks.npz")
    still = {k: -fam.horizon * float(np.linalg.norm(tasks[k], axis=-1).mean()) for k in ("test", "train")}
    # final: mean over seeds (each seed); last 3: the mean of the last 3 evaluations (-20, -30, -40)
    assert rows[("cheetah-vel-ood", "test")] == [
        "-60.0 (-50.0 / -70.0)",
        "-30.0",
        "-90.0 (-90.0)",
        "-30.0",
        f"{still['test']:.1f}",
    ]
    assert rows[("cheetah-vel-ood", "train")] == [
        "-6.0 (-5.0 / -7.0)",
        "-3.0",
        "-9.0 (-9.0)",
        "-3.0",
        f"{still['train']:.1f}",
    ]
    # seed 0's per-epoch means -15, -6, -4; seed 1's -30, -30, -20: epoch 0 -22.5, final -12, best epoch -12
    assert rows[("MIER (cross-task relabeling)", "2")] == ["-22.5", "-12.0 (-4.0 / -20.0)", "-12.0"]
    assert rows[("MIER without cross-task relabeling", "1")] == ["-15.0", "-19.0 (-19.0)", "-15.0"]
    assert rows[("PEARL, same adaptation budget", "1")] == ["-50.0", "-50.0 (-50.0)", "-50.0"]
    one = -fam.horizon * float(np.linalg.norm(tasks["test"][0]))
    assert f"Test tasks extrapolated: the first 1; standing still: {one:.1f}." in text
