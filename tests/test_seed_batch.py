"""Seeds as a batch dimension: S runs' gradient steps as one step over stacked weights (agents/seed_batch.py).

Oracle: each run of the batched step must equal its own plain ``PearlAgent.update`` on the same batch and noise
(losses, diagnostics, updated weights and Adam moments) to float tolerance. Then the trainer: batched runs write
the same rows as separate runs, resume exactly (batched or alone) and refuse what cannot be batched.
"""

from __future__ import annotations

import copy
import importlib
import os
import signal
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from metarelabel.agents.networks import EnsembleMLP, linear
from metarelabel.agents.pearl import PearlAgent
from metarelabel.agents.seed_batch import SeedBatchedPearl
from metarelabel.cli import main, parse_seeds
from metarelabel.config.presets import apply_overrides, make_config
from metarelabel.config.schema import AgentConfig, ConfigError
from metarelabel.data.types import TorchMetaBatch, TorchTransitions
from metarelabel.train import TrainingInterrupted, read_checkpoint, train, train_seeds
from tests.test_config_cli import tiny_overrides
from tests.test_reliability import rows

train_mod = importlib.import_module("metarelabel.train")

OBS, ACT, T, B, NC = 3, 2, 3, 16, 8
LONGER = {"collect.num_iterations": "4", "collect.num_train_steps_per_itr": "6", "checkpoint_every": "1"}


def _batch(gen: torch.Generator, weight: bool = False, bootstrap: bool = False) -> TorchMetaBatch:
    def tr(n: int, with_extra: bool) -> TorchTransitions:
        r = lambda *s: torch.randn(*s, generator=gen)  # noqa: E731
        return TorchTransitions(
            obs=r(T, n, OBS),
            action=torch.tanh(r(T, n, ACT)),
            reward=r(T, n),
            next_obs=r(T, n, OBS),
            terminated=(torch.rand(T, n, generator=gen) < 0.2).float(),
            truncated=torch.zeros(T, n),
            log_prob=r(T, n),
            pre_tanh=r(T, n, ACT),
            weight=torch.rand(T, n, generator=gen) * 2 if with_extra and weight else None,
            bootstrap=(
                torch.where(torch.rand(T, n, generator=gen) < 0.5, r(T, n), torch.tensor(float("nan")))
                if with_extra and bootstrap
                else None
            ),
        )

    z = torch.zeros(T)
    return TorchMetaBatch(task_ids=z, tasks=z, relabeled=z.bool(), rl=tr(B, True), context=tr(NC, False))


def _agents(n: int, cfg: AgentConfig) -> list[PearlAgent]:
    return [PearlAgent(OBS, ACT, cfg, torch.device("cpu"), torch.Generator().manual_seed(100 + s)) for s in range(n)]


CFG = AgentConfig(net_size=32, n_layers=2, encoder_hidden=(24, 24), latent_dim=4, init="fan_in")


@pytest.mark.parametrize(
    "cfg",
    [CFG, replace(CFG, use_information_bottleneck=False), replace(CFG, use_next_obs_in_context=True)],
    ids=["ib", "point-estimate", "next-obs"],
)
def test_each_run_of_the_batched_step_is_its_plain_step(cfg):
    """3 steps of 3 runs (one with weights and a partial bootstrap, one with neither): every run's diagnostics,
    weights and Adam moments equal those of its own plain update."""
    plain, stacked = _agents(3, cfg), _agents(3, cfg)
    step = SeedBatchedPearl(stacked)
    data = torch.Generator().manual_seed(0)
    for it in range(3):
        batches = [_batch(data, weight=True, bootstrap=True), _batch(data), _batch(data, bootstrap=True)]
        seeds = [1000 * it + s for s in range(3)]
        want = [a.update(b, torch.Generator().manual_seed(sd)) for a, b, sd in zip(plain, batches, seeds, strict=True)]
        got = step.update(batches, [torch.Generator().manual_seed(sd) for sd in seeds])
        for w, g in zip(want, got, strict=True):
            assert list(w) == list(g)  # same diagnostics, same order (the filled-in fields' dropped)
            for k in w:
                torch.testing.assert_close(g[k], w[k], rtol=2e-5, atol=1e-6, msg=k)
    step.export_optimizers()
    for a, b in zip(plain, stacked, strict=True):
        for (n, p), q in zip(a.named_parameters(), b.parameters(), strict=True):
            torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-6, msg=n)
        for name in ("critic_optim", "actor_optim"):
            sa, sb = getattr(a, name).state_dict(), getattr(b, name).state_dict()
            assert sa["param_groups"] == sb["param_groups"]
            for i, st in sa["state"].items():
                assert float(st["step"]) == float(sb["state"][i]["step"]) == 3
                for m in ("exp_avg", "exp_avg_sq"):
                    torch.testing.assert_close(sb["state"][i][m], st[m], rtol=1e-4, atol=1e-9)


def test_runs_do_not_leak_into_each_other():
    """A run's step does not depend on the other runs' data: changing run 1's batch leaves run 0 unchanged."""
    data = torch.Generator().manual_seed(3)
    b0, b1, b1_other = _batch(data), _batch(data), _batch(data)
    outs = []
    for other in (b1, b1_other):
        agents = _agents(2, CFG)
        info = SeedBatchedPearl(agents).update([b0, other], [torch.Generator().manual_seed(s) for s in (5, 6)])
        outs.append((info[0], [p.detach().clone() for p in agents[0].parameters()]))
    assert all(torch.equal(outs[0][0][k], outs[1][0][k]) for k in outs[0][0])
    assert all(torch.equal(p, q) for p, q in zip(outs[0][1], outs[1][1], strict=True))


def test_stacked_layers_apply_each_runs_weights_to_its_rows():
    """networks.linear and EnsembleMLP with stacked weights against per-run plain computations."""
    g = torch.Generator().manual_seed(1)
    w, b, x = torch.randn(3, 5, 4, generator=g), torch.randn(3, 5, generator=g), torch.randn(3, 2, 7, 4, generator=g)
    out = linear(x, w, b)
    for s in range(3):
        torch.testing.assert_close(out[s], x[s] @ w[s].T + b[s])
    nets = [EnsembleMLP(2, 4, 1, [6], torch.Generator().manual_seed(s)) for s in range(3)]
    params = {k: torch.stack([dict(n.named_parameters())[k] for n in nets]) for k, _ in nets[0].named_parameters()}
    xs = torch.randn(3, 9, 4, generator=g)
    got = torch.func.functional_call(nets[0], params, (xs,))
    assert got.shape == (3, 2, 9, 1)
    for s in range(3):
        torch.testing.assert_close(got[s], nets[s](xs[s]))


def test_the_agents_read_their_runs_current_weights():
    """After batched steps each run's own agent (collection, evaluation, strategies use it) acts with its weights."""
    agents = _agents(2, CFG)
    step = SeedBatchedPearl(agents)
    before = [copy.deepcopy(a.policy.state_dict()) for a in agents]
    data = torch.Generator().manual_seed(4)
    step.update([_batch(data), _batch(data)], [None, None])
    for s, a in enumerate(agents):
        assert not torch.equal(a.policy.net.out.bias, before[s]["net.out.bias"])
        assert torch.equal(a.policy.net.out.bias, step.params["policy.net.out.bias"][s])


def test_refuses_runs_that_cannot_share_a_step():
    with pytest.raises(ValueError, match="another agent config"):
        SeedBatchedPearl([*_agents(1, CFG), *_agents(1, replace(CFG, kl_lambda=0.5))])
    step = SeedBatchedPearl(_agents(2, CFG))
    with pytest.raises(ValueError, match="expected 2 batches"):
        step.update([_batch(torch.Generator())], [None])


# ---------------------------------------------------------------------------- the trainer


def _cfgs(seeds, algo="pearl", **over):
    base = make_config("point-robot", preset="fast", algo=algo)
    return [apply_overrides(base, {**tiny_overrides(algo), "seed": str(s), **over}) for s in seeds]


@pytest.mark.parametrize("algo", ["pearl", "htr-ec", "drat"])
def test_batched_runs_write_the_rows_of_separate_runs(tmp_path, algo):
    cfgs = _cfgs([0, 1], algo)
    batched = [tmp_path / f"b{s}" for s in (0, 1)]
    train_seeds(cfgs, batched, quiet=True)
    for s, c in enumerate(cfgs):
        alone = tmp_path / f"a{s}"
        train(c, run_dir=alone, quiet=True)
        a, b = _numeric_rows(alone), _numeric_rows(batched[s])
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=1e-6, err_msg=k)
        assert (batched[s] / "eval.json").is_file() and (batched[s] / "checkpoints" / "last.pt").is_file()


def _numeric_rows(run: Path) -> dict[str, np.ndarray]:
    header, *body = (run / "progress.csv").read_text().splitlines()
    cols = header.split(",")
    vals = np.array([[float(x) if x else np.nan for x in r.split(",")] for r in body])
    return {c: vals[:, i] for i, c in enumerate(cols) if not c.startswith("time/")}


def test_interrupted_batched_runs_resume_exactly_batched_or_alone(tmp_path, monkeypatch):
    """SIGINT mid-iteration checkpoints every run; resuming them together gives the uninterrupted rows, and so
    does resuming one alone (its checkpoint holds its own optimizer state)."""
    ref = [tmp_path / f"ref{s}" for s in (0, 1)]
    train_seeds(_cfgs([0, 1], **LONGER), ref, quiet=True)
    runs = [tmp_path / f"run{s}" for s in (0, 1)]
    real = train_mod.Trainer.record_step
    calls = {"n": 0}

    def record_then_signal(self, *a):
        real(self, *a)
        calls["n"] += 1
        if calls["n"] == 2 * 9:  # iteration 1, step 3 of 6, both runs
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(train_mod.Trainer, "record_step", record_then_signal)
    with pytest.raises(TrainingInterrupted, match=f"--resume {runs[0]} {runs[1]}"):
        train_seeds(_cfgs([0, 1], **LONGER), runs, quiet=True)
    monkeypatch.setattr(train_mod.Trainer, "record_step", real)
    for r in runs:
        st = read_checkpoint(r / "checkpoints" / "last.pt")
        assert (st["iteration"], st["phase"], st["train_done"]) == (1, "train", 3)
    alone = tmp_path / "alone"
    import shutil

    shutil.copytree(runs[1], alone)
    (alone / "run.lock").unlink(missing_ok=True)
    assert main(["train", "--quiet", "--resume", str(runs[0]), str(runs[1])]) == 0
    assert rows(runs[0]) == rows(ref[0]) and rows(runs[1]) == rows(ref[1])
    train(None, run_dir=alone, resume=True, quiet=True)
    a, b = _numeric_rows(alone), _numeric_rows(ref[1])
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-6, err_msg=k)


def test_what_cannot_be_batched_trains_one_run_after_the_other(tmp_path, capsys):
    cfgs = _cfgs([0, 1], "mier")
    train_seeds(cfgs, [tmp_path / "m0", tmp_path / "m1"])
    assert "one after the other: mier's agent" in capsys.readouterr().out
    assert all((tmp_path / f"m{s}" / "eval.json").is_file() for s in (0, 1))


def test_bad_seed_groups_are_refused_before_any_work(tmp_path):
    a, b = _cfgs([0, 1])
    with pytest.raises(ConfigError, match="differ in more than their seed"):
        train_seeds([a, replace(b, agent=replace(b.agent, kl_lambda=0.5))], [tmp_path / "x", tmp_path / "y"])
    with pytest.raises(ConfigError, match="seed twice"):
        train_seeds([a, a], [tmp_path / "x", tmp_path / "y"])
    with pytest.raises(ConfigError, match="one config per run"):
        train_seeds([a], [tmp_path / "x", tmp_path / "y"])
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


@pytest.mark.parametrize(
    ("spec", "seeds"), [("0-4", [0, 1, 2, 3, 4]), ("3", [3]), ("0,3,7", [0, 3, 7]), (" 1-2, 9", [1, 2, 9])]
)
def test_parse_seeds(spec, seeds):
    assert parse_seeds(spec) == seeds


@pytest.mark.parametrize(
    ("spec", "why"),
    [("a", "not a seed"), ("4-2", "empty range"), ("1,1", "twice"), ("0-300", "more than"), ("", "not a seed")],
)
def test_parse_seeds_refuses(spec, why):
    with pytest.raises(ConfigError, match=why):
        parse_seeds(spec)


def test_cli_seeds_writes_one_run_directory_per_seed(tmp_path, capsys):
    from tests.test_config_cli import TINY

    over = [f"{k}={v}" for k, v in TINY.items()]
    assert (
        main(["train", "--family", "point-robot", "--seeds", "0,2", "--run-dir", str(tmp_path), "--quiet", *over]) == 0
    )
    for s in (0, 2):
        assert (tmp_path / f"s{s}" / "eval.json").is_file()
        assert f'"seed": {s}' in (tmp_path / f"s{s}" / "config.json").read_text()
    assert main(["train", "--family", "point-robot", "--seeds", "0", "--seed", "1", *over]) == 2
    assert "not both" in capsys.readouterr().err


def test_sweep_trains_the_seeds_of_a_point_together(tmp_path):
    """seed_batch: each point's two seeds train in one worker (batched) and write the rows the plain sweep
    writes; a rerun skips them; a group that fails reports every one of its points."""
    from metarelabel.experiments.sweep import load_spec, parse_spec, run_sweep, seed_groups
    from tests.test_sweep_report import write_spec

    axes = {"agent.kl_lambda": [0.5]}
    plain = load_spec(write_spec(tmp_path / "plain.toml", tmp_path / "plain", axes=axes))
    assert run_sweep(plain, workers=1, log=lambda s: None).counts()["done"] == 2
    spec = load_spec(write_spec(tmp_path / "b.toml", tmp_path / "b", axes=axes))
    lines: list[str] = []
    summary = run_sweep(spec, workers=1, log=lines.append, seed_batch=True)
    assert summary.counts()["done"] == 2, summary.format()
    for s in (0, 1):
        a = _numeric_rows(tmp_path / "plain" / "pearl" / "kl_lambda=0.5" / f"s{s}")
        b = _numeric_rows(tmp_path / "b" / "pearl" / "kl_lambda=0.5" / f"s{s}")
        for k in a:
            np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=1e-6, err_msg=k)
    assert run_sweep(spec, workers=1, log=lambda s: None, seed_batch=True).counts()["skipped"] == 2
    with pytest.raises(ConfigError, match="seed_batch must be true or false"):
        parse_spec({"root": str(tmp_path / "x"), "seed_batch": "yes"})
    from metarelabel.experiments.sweep import expand

    mixed = parse_spec({"root": str(tmp_path / "m"), "algos": ["pearl", "mier"], "seeds": [0, 1]})
    units = seed_groups([(p, "run") for p in expand(mixed)], batch=True)
    assert [len(u) for u in units] == [2, 1, 1]  # PEARL's seeds together, MIER's alone


def test_sweep_plan_gives_a_seed_group_the_cores_of_its_worker(tmp_path):
    from metarelabel.experiments.sweep import parse_spec, plan_sweep

    spec = parse_spec({"root": str(tmp_path / "r"), "seeds": [0, 1]})
    assert plan_sweep(spec, cores=2).num_threads == 1  # two points, two workers
    plan = plan_sweep(spec, cores=2, seed_batch=True)
    assert (plan.workers, plan.num_threads) == (1, 2)  # one group, one worker with both cores


def test_bench_seed_batch_prints_both_sides_for_each_size(capsys):
    import json

    from tests.test_config_cli import TINY

    over = [f"{k}={v}" for k, v in TINY.items() if k != "progress_bar"]
    argv = ["bench", "--seed-batch", "2", "--steps", "2", "--seed-batch-overrides", "agent.kl_lambda=0.5"]
    assert main([*argv, "--", *over]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["seed_batch"]["batched_overrides"] == {"agent.kl_lambda": "0.5"}
    assert out["seed_batch"]["overrides"]["agent.net_size"] == "16"
    assert out["machine"]["torch"] == torch.__version__
    res = out["seed_batch"]["results"]
    assert [r["runs"] for r in res] == [2]
    for r in res:
        for side in ("sequential", "batched"):
            assert r[side]["step_of_all_runs_s"] > 0
            assert r[side]["step_per_run_s"] == pytest.approx(r[side]["step_of_all_runs_s"] / r["runs"])
        ratio = r["sequential"]["step_of_all_runs_s"] / r["batched"]["step_of_all_runs_s"]
        assert r["speedup_gradient_steps"] == pytest.approx(ratio)
    assert main(["bench", "--seed-batch", "1,x"]) == 2
    assert main(["bench", "--seed-batch", "0"]) == 2


def test_import_stacks_each_runs_own_optimizer_state():
    """Agents that already stepped (a resumed run): the stacked Adam state is their states stacked, step kept;
    runs that stepped differently, or only some with state, are refused."""
    data = torch.Generator().manual_seed(7)
    agents = _agents(2, CFG)
    for s, a in enumerate(agents):
        for _ in range(s + 1):
            a.update(_batch(data), torch.Generator().manual_seed(s))
    with pytest.raises(ValueError, match="different numbers of steps"):
        SeedBatchedPearl(agents)
    agents = _agents(3, CFG)
    for a in agents[:2]:
        a.update(_batch(data), torch.Generator().manual_seed(1))
    with pytest.raises(ValueError, match="some runs have optimizer state and some not"):
        SeedBatchedPearl(agents)
    agents = _agents(2, CFG)
    for a in agents:
        a.update(_batch(data), torch.Generator().manual_seed(2))
        a.update(_batch(data), torch.Generator().manual_seed(3))
    want = [{n: copy.deepcopy(getattr(a, n).state_dict()) for n in ("critic_optim", "actor_optim")} for a in agents]
    step = SeedBatchedPearl(agents)
    for name, opt in step.optims.items():
        for i, p in enumerate(q for g in opt.param_groups for q in g["params"]):
            st = opt.state[p]
            assert float(st["step"]) == 2
            for m in ("exp_avg", "exp_avg_sq"):
                torch.testing.assert_close(st[m], torch.stack([w[name]["state"][i][m] for w in want]))


def test_construction_checks_and_shared_precision():
    with pytest.raises(ValueError, match="^SeedBatchedPearl needs at least one agent$"):
        SeedBatchedPearl([])
    (single,) = _agents(1, CFG)  # one run is a batch of one
    (info,) = SeedBatchedPearl([single]).update([_batch(torch.Generator().manual_seed(9))], [None])
    assert torch.isfinite(info["train/qf_loss"])
    with_history, without = _batch(torch.Generator()), _batch(torch.Generator())
    with_history = replace(with_history, rl=replace(with_history.rl, history=torch.zeros(T, B, 4)))
    with pytest.raises(ValueError, match="^some runs' batches have history windows and some not: runs must share"):
        SeedBatchedPearl(_agents(2, CFG)).update([with_history, without], [None, None])

    class Other(PearlAgent):
        pass

    a, b = _agents(2, CFG)
    other = Other(OBS, ACT, CFG, torch.device("cpu"), torch.Generator().manual_seed(0))
    with pytest.raises(TypeError, match="agent 1 is a Other; seed batching supports PearlAgent only"):
        SeedBatchedPearl([a, other])
    a, b, c = _agents(3, CFG)
    b.precision_choice = replace(b.precision_choice, chosen="bf16")
    c.precision_choice = replace(c.precision_choice, chosen="bf16")
    SeedBatchedPearl([a, b, c])
    assert b.precision == c.precision == a.precision == "fp32"  # the group runs in run 0's precision
    assert not any(p.requires_grad for p in b.parameters())  # views of the stacked weights, trained only there


def test_batched_bf16_step_is_each_runs_plain_bf16_step():
    """Under agent.precision=bf16 both paths autocast the same way (emulated where bf16 is not native)."""
    cfg = replace(CFG, precision="bf16")
    with pytest.warns(UserWarning) if not _native_bf16() else _nullcontext():
        plain, stacked = _agents(2, cfg), _agents(2, cfg)
    step = SeedBatchedPearl(stacked)
    data = torch.Generator().manual_seed(8)
    batches = [_batch(data), _batch(data)]
    want = [a.update(b, torch.Generator().manual_seed(s)) for s, (a, b) in enumerate(zip(plain, batches, strict=True))]
    got = step.update(batches, [torch.Generator().manual_seed(s) for s in range(2)])
    fp32 = [
        a.update(b, torch.Generator().manual_seed(s))
        for s, (a, b) in enumerate(zip(_agents(2, CFG), batches, strict=True))
    ]
    for w, g, f in zip(want, got, fp32, strict=True):
        for k in ("train/qf_loss", "train/vf_loss", "train/policy_loss"):
            # the batched bf16 step is much closer to the plain bf16 step than to fp32 (bf16 really was on)
            assert abs(float(g[k] - w[k])) < 0.5 * abs(float(w[k] - f[k])), k
    with pytest.raises(ValueError, match="expected 2 batches and generators, got 2 and 1"):
        step.update(batches, [None])


def _native_bf16() -> bool:
    from metarelabel.agents.precision import native_bf16

    return native_bf16(torch.device("cpu"))


def _nullcontext():
    import contextlib

    return contextlib.nullcontext()
