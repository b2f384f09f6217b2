"""Config parsing and validation, CLI entry points end to end on tiny budgets, run-directory contents, seeding."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from metarelabel import apply_overrides, from_dict, load_run, make_config, train, validate
from metarelabel.cli import main
from metarelabel.config import ConfigError, RunConfig, to_dict
from metarelabel.config.presets import help_rows
from metarelabel.logger import read_progress

TINY = {
    "collect.num_iterations": "2",
    "collect.num_initial_steps": "40",
    "collect.num_tasks_sample": "2",
    "collect.num_steps_prior": "20",
    "collect.num_steps_posterior": "20",
    "collect.num_extra_rl_steps_posterior": "20",
    "collect.num_train_steps_per_itr": "3",
    "collect.meta_batch": "2",
    "collect.batch_size": "8",
    "collect.embedding_batch_size": "8",
    "env.n_train_tasks": "4",
    "env.n_test_tasks": "2",
    "eval.num_steps_per_eval": "60",
    "eval.num_exp_traj_eval": "1",
    "eval.every": "1",
    "agent.net_size": "16",
    "agent.n_layers": "1",
    "agent.encoder_hidden": "(16,)",
    "progress_bar": "false",
}


TINY_AGENT: dict[str, dict[str, str]] = {
    "mier": {"agent.model_hidden": "(16,)"},
    "mql": {
        "agent.net_size": "16",
        "agent.context_hidden": "8",
        "agent.snap_iter_nums": "2",
        "agent.main_snap_iter_nums": "2",
        "agent.adapt_batch_size": "32",
    },
}
"""Tiny sizes of agent settings that only some algorithms have (TINY's agent keys are PEARL's)."""


def tiny_overrides(algo: str) -> dict[str, str]:
    """TINY for ``algo``: the agent keys its agent has, plus its own tiny sizes."""
    from dataclasses import fields

    from metarelabel.algorithms import get_algorithm

    mine = {f.name for f in fields(get_algorithm(algo).agent_config)}
    keep = {k: v for k, v in TINY.items() if not k.startswith("agent.") or k.split(".")[1] in mine}
    return {**keep, **TINY_AGENT.get(get_algorithm(algo).name, {})}


def tiny_config(**extra: str) -> RunConfig:
    return apply_overrides(make_config("point-robot", preset="fast"), {**TINY, **extra})


def test_paper_preset_matches_reference_sparse_point_robot():
    cfg = make_config("point-robot", preset="paper")
    c, a, e = cfg.collect, cfg.agent, cfg.eval
    assert (cfg.env.n_train_tasks, cfg.env.n_test_tasks) == (80, 20)
    assert (c.num_initial_steps, c.num_tasks_sample, c.num_steps_prior, c.num_steps_posterior) == (
        200,
        10,
        100,
        900,
    )
    assert (c.num_extra_rl_steps_posterior, c.num_train_steps_per_itr, c.embedding_batch_size) == (
        0,
        1000,
        1024,
    )
    assert (c.meta_batch, c.batch_size, c.num_iterations) == (16, 256, 500)
    assert (a.discount, a.reward_scale, a.kl_lambda, a.latent_dim, a.net_size, a.n_layers) == (
        0.9,
        100,
        1.0,
        5,
        300,
        3,
    )
    assert a.encoder_hidden == (200, 200, 200) and a.soft_target_tau == 0.005
    assert (e.num_steps_per_eval, e.num_exp_traj_eval, e.num_evals) == (400, 5, 2)


def test_overrides_are_typed():
    cfg = apply_overrides(
        RunConfig(),
        {
            "agent.kl_lambda": "0.5",
            "agent.encoder_hidden": "(8, 8)",
            "reward.rl": "sparse",
            "tensorboard": "false",
            "env.params.goal_radius": "1.5",
        },
    )
    assert cfg.agent.kl_lambda == 0.5 and cfg.agent.encoder_hidden == (8, 8)
    assert cfg.reward.rl == "sparse" and cfg.tensorboard is False
    assert cfg.env.params == {"goal_radius": 1.5}


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("agent.kl_lamda", "1", "did you mean 'agent.kl_lambda'"),
        ("collect.meta_batch", "x", "expected an integer"),
        ("collect.meta_batch", "0", "must be > 0"),
        ("agent.discount", "1.5", "[0, 1]"),
        ("reward.rl", "shaped", "allowed: dense, sparse"),
        ("device", "tpu", "allowed: auto, cpu"),
        ("agent", "3", "is a section"),
    ],
)
def test_bad_overrides_raise_clear_errors(key, value, message):
    with pytest.raises(ConfigError, match=None) as err:
        validate(apply_overrides(RunConfig(), {key: value}))
    assert message in str(err.value)


def test_config_round_trip_and_help():
    cfg = tiny_config(seed="7")
    again = from_dict(json.loads(json.dumps(to_dict(cfg))))
    assert again == cfg
    keys = [k for k, _, _ in help_rows()]
    assert "agent.kl_lambda" in keys and "collect.meta_batch" in keys
    assert {"relabel.k", "relabel.hindsight_state", "relabel.ec_cell_size"} <= set(keys), "every strategy's settings"
    assert all(doc for _, _, doc in help_rows()), "every config field has a docstring"
    assert dict((k, d) for k, _, d in help_rows())["relabel.ec_cell_size"].startswith("[htr-ec]")


def test_cli_bad_input_exits_2(capsys):
    assert main(["train", "agent.nope=1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("metarelabel: error:") and "unknown config key" in err
    assert main(["train", "--preset", "slow"]) == 2
    assert "unknown preset 'slow'" in capsys.readouterr().err
    assert main(["train", "--family", "point-robbot"]) == 2
    assert "did you mean 'point-robot'" in capsys.readouterr().err


def test_train_eval_plot_list_end_to_end(tmp_path: Path, capsys):
    run = tmp_path / "run"
    overrides = [f"{k}={v}" for k, v in TINY.items()]
    assert main(["train", "--run-dir", str(run), "--seed", "3", *overrides]) == 0
    out = capsys.readouterr().out
    assert "Final evaluation" in out and "test" in out
    for name in (
        "config.json",
        "progress.csv",
        "eval.json",
        "tasks.npz",
        "learning_curve.png",
        "checkpoints/last.pt",
    ):
        assert (run / name).exists(), name
    assert list((run / "tb").iterdir()), "TensorBoard events written"
    assert json.loads((run / "config.json").read_text())["seed"] == 3
    prog = read_progress(run / "progress.csv")
    assert len(prog["Iteration"]) == 2
    assert "AverageReturn_all_test_tasks" in prog and "eval_test/return_ep03" in prog
    final = json.loads((run / "eval.json").read_text())
    assert np.asarray(final["returns"]["test"]).shape == (2, 1, 3)  # tasks x runs (fast: 1) x trajectories

    # an existing run directory is refused without --overwrite
    assert main(["train", "--run-dir", str(run), *overrides]) == 2
    assert "exists" in capsys.readouterr().err

    assert main(["eval", str(run), "--json", str(tmp_path / "e.json")]) == 0
    assert "success last" in capsys.readouterr().out
    assert main(["eval", str(run), "--stochastic"]) == 0
    assert "success last" in capsys.readouterr().out
    # another protocol: 40 steps = 2 trajectories per run, none of them with prior z
    assert (
        main(["eval", str(run), "--steps-per-eval", "40", "--exp-traj", "0", "--json", str(tmp_path / "e2.json")]) == 0
    )
    assert np.asarray(json.loads((tmp_path / "e2.json").read_text())["returns"]["test"]).shape == (2, 1, 2)
    assert main(["eval", str(run), "--steps-per-eval", "0"]) == 2
    assert main(["plot", str(run), "-o", str(tmp_path / "fig.png")]) == 0
    assert (tmp_path / "fig.png").stat().st_size > 1000
    assert main(["list"]) == 0
    assert "point-robot" in capsys.readouterr().out


def test_same_seed_same_progress(tmp_path: Path):
    def rows(d: Path) -> list[str]:
        header, *body = (d / "progress.csv").read_text().splitlines()
        cols = header.split(",")
        keep = [i for i, c in enumerate(cols) if not c.startswith("time/")]
        return [",".join(r.split(",")[i] for i in keep) for r in body]

    train(tiny_config(seed="5"), run_dir=tmp_path / "a", quiet=True)
    train(tiny_config(seed="5"), run_dir=tmp_path / "b", quiet=True)
    train(tiny_config(seed="6"), run_dir=tmp_path / "c", quiet=True)
    assert rows(tmp_path / "a") == rows(tmp_path / "b")
    assert rows(tmp_path / "a") != rows(tmp_path / "c")


def test_api_load_adapt_act(tmp_path: Path):
    from metarelabel.envs import FamilyEnv

    res = train(tiny_config(), run_dir=tmp_path / "r", quiet=True)
    run = load_run(res.run_dir)
    env = FamilyEnv(run.family, task=run.split.test[0], reward_kind=run.config.reward.context)
    adapter = run.adapter()
    prior_mean = adapter.posterior_mean.copy()
    for episode in range(2):
        obs, _ = env.reset(seed=episode)
        done = False
        while not done:
            action = adapter.act(obs)
            assert action.shape == (2,) and np.all(np.abs(action) <= 1)
            nxt, reward, terminated, truncated, _ = env.step(action)
            adapter.observe(obs, action, reward, nxt)
            obs, done = nxt, terminated or truncated
        adapter.end_episode()
    assert adapter.episodes == 2
    assert not np.allclose(adapter.posterior_mean, prior_mean), "the posterior moved after observing context"


def test_bench_prints_json_with_the_documented_fields(capsys):
    assert main(["bench", "--presets", "fast", "--steps", "1", "--no-envs"]) == 0
    out = json.loads(capsys.readouterr().out)
    (res,) = out["results"]
    for key in (
        "grad_steps_per_s",
        "gflop_per_grad_step",
        "matmul_gflops",
        "collect_env_steps_per_s",
        "eval_s",
        "peak_rss_mb",
        "fraction_of_matmul_rate",
        "matmul_gflops_step_shape",
    ):
        assert res[key] > 0, key
    assert res["matmul_step_shape"] == "1024x64 @ 64x64"  # fast: 8 tasks x 128 rows, 64-wide layers
    assert (res["precision"], res["precision_requested"]) == ("fp32", "fp32")
    assert {"cpu_capabilities", "torch_build"} <= set(out["machine"])
    assert main(["bench", "--presets", "nope"]) == 2


def test_bare_train_is_the_main_job_and_family_alone_means_pearl():
    from metarelabel.cli import MAIN_JOB, _build_config, build_parser

    parse = build_parser().parse_args
    main_job = _build_config(parse(["train"]))
    assert (main_job.env.family, main_job.algo, type(main_job.relabel).__name__) == (
        "point-robot-far",
        "htr-ec",
        "ECConfig",
    )
    assert main_job.relabel.k == float(MAIN_JOB[2]["relabel.k"]) == 0.3
    assert main_job.reward.rl == main_job.reward.context == main_job.reward.eval == "sparse"
    assert _build_config(parse(["train", "relabel.k=0.5"])).relabel.k == 0.5  # user overrides win
    dense = _build_config(parse(["train", "--family", "point-robot"]))
    assert (dense.algo, type(dense.relabel).__name__) == ("pearl", "StrategyConfig")
    ser = _build_config(parse(["train", "--algo", "htr-ser"]))
    assert (ser.env.family, ser.relabel.k) == ("point-robot", 0.8)


def test_config_json_of_the_flat_relabel_format_still_loads():
    """config.json of checkpoint format 2 had one flat relabel section for every strategy plus its name."""
    new = make_config("point-robot-far", algo="htr-ec", **{"relabel.k": "0.3"})
    old = to_dict(new)
    old["relabel"] = {
        "strategy": "htr-ec",
        **old["relabel"],
        "hindsight_state": "final",  # an HTR-SER setting, which HTR-EC ignored
        "only_unrewarded": False,
    }
    assert from_dict(old) == new


def test_help_config_shows_each_keys_value_in_the_config_the_command_line_builds(capsys):
    assert main(["train", "--help-config", "--family", "cheetah-vel", "--algo", "mier", "agent.net_size=77"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("# value: the mier config on cheetah-vel, preset fast")
    rows = {}
    for line in lines[2:]:
        key, tp, value = line.split()[:3]
        rows.setdefault(key, []).append((tp, value, line))
    assert [v for _, v, _ in rows["agent.net_size"] if v != "-"] == ["77"]  # only MIER's row has a value
    assert any("[mier]" in line for _, v, line in rows["agent.net_size"] if v == "77")
    assert rows["collect.num_iterations"][0][:2] == ("int", "80")  # cheetah-vel's fast preset
    assert rows["relabel.k"][0][1] == "-"  # an HTR setting, not MIER's
    assert all(not tp.startswith("<class") for r in rows.values() for tp, _, _ in r)
    assert main(["train", "--help-config"]) == 0  # without --family/--algo: the main job
    main_rows = {ln.split()[0]: ln.split()[2] for ln in capsys.readouterr().out.splitlines()[2:]}
    got = (main_rows["algo"], main_rows["env.family"], main_rows["relabel.k"])
    assert got == ("'htr-ec'", "'point-robot-far'", "0.3")


def test_help_config_of_a_bad_command_line_is_one_line(capsys):
    assert main(["train", "--help-config", "--family", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("metarelabel: error: unknown family 'nope'")


def test_a_closed_stdout_ends_the_command_quietly():
    import subprocess
    import sys

    cmd = [sys.executable, "-c", "import sys; from metarelabel.cli import main; sys.exit(main())", "train"]
    cmd.append("--help-config")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None
    proc.stdout.close()  # the reader is gone before the first line (as `| head -0`): every write fails with EPIPE
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 141 and b"Traceback" not in err, err.decode()
