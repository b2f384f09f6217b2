"""``agent.precision=auto`` (agents/precision.py) and the machine record of ``metarelabel bench``.

Both branches of the native check are monkeypatched; one test runs the real detection and probe on this machine.
"""

from __future__ import annotations

import json

import pytest
import torch

import metarelabel.agents.pearl as pearl_mod
import metarelabel.agents.precision as prec
from metarelabel.agents.pearl import PearlAgent
from metarelabel.config import AgentConfig
from tests.test_oracle_losses import _meta

CPU = torch.device("cpu")


def _agent(**kw) -> PearlAgent:
    cfg = AgentConfig(latent_dim=2, net_size=8, n_layers=1, encoder_hidden=(8,), **kw)
    return PearlAgent(2, 1, cfg, CPU, torch.Generator().manual_seed(0))


def _no_probe(*a, **k):
    raise AssertionError("the probe must not run")


def test_fixed_precisions_are_taken_as_given_and_unknown_ones_refused(monkeypatch):
    monkeypatch.setattr(prec, "bf16_probe_speedup", _no_probe)
    for p in ("fp32", "bf16"):
        choice = prec.resolve_precision(p, CPU, 4, [8], native=False)
        assert (choice.requested, choice.chosen, choice.probe_speedup) == (p, p, None)
    with pytest.raises(ValueError, match="'fp32', 'bf16' or 'auto', got 'fp16'"):
        prec.resolve_precision("fp16", CPU, 4, [8])


def test_auto_without_native_bf16_is_fp32_without_probing(monkeypatch):
    monkeypatch.setattr(prec, "bf16_probe_speedup", _no_probe)
    monkeypatch.setattr(pearl_mod, "native_bf16", lambda device: False)
    agent = _agent(precision="auto")
    assert agent.precision == "fp32"
    assert "not native" in agent.precision_choice.reason


@pytest.mark.parametrize(
    ("speedup", "want"), [(2.0, "bf16"), (prec.PROBE_MIN_SPEEDUP, "bf16"), (1.19, "fp32"), (0.6, "fp32")]
)
def test_auto_with_native_bf16_follows_the_probe(monkeypatch, speedup, want):
    seen = []

    def probe(in_dim, hidden, device):
        seen.append((in_dim, list(hidden), device.type))
        return speedup

    monkeypatch.setattr(prec, "bf16_probe_speedup", probe)
    monkeypatch.setattr(pearl_mod, "native_bf16", lambda device: True)
    agent = _agent(precision="auto")
    assert agent.precision == want
    assert agent.precision_choice.probe_speedup == pytest.approx(speedup)
    assert seen == [(2 + 2, [8], "cpu")]  # the probe has the policy/V input (obs + z) and hidden widths


def test_auto_bf16_runs_the_update_under_autocast_and_fp32_does_not(monkeypatch):
    """The resolved choice, not the configured word, decides the update's precision."""
    monkeypatch.setattr(pearl_mod, "native_bf16", lambda device: True)
    seen: dict[str, set[torch.dtype]] = {}
    for speedup, name in ((3.0, "bf16"), (1.0, "fp32")):
        monkeypatch.setattr(prec, "bf16_probe_speedup", lambda *a, s=speedup: s)
        agent = _agent(precision="auto")
        seen[name] = set()
        agent.qf.register_forward_pre_hook(
            lambda m, args, n=name: (
                seen[n].add(torch.get_autocast_dtype("cpu")) if torch.is_autocast_enabled("cpu") else seen[n].add(None)
            )
        )
        agent.update(_meta(3, 5, 0), torch.Generator().manual_seed(0))
    assert seen == {"bf16": {torch.bfloat16}, "fp32": {None}}


def test_a_resumed_auto_agent_keeps_the_precision_it_started_with(monkeypatch):
    monkeypatch.setattr(pearl_mod, "native_bf16", lambda device: True)
    monkeypatch.setattr(prec, "bf16_probe_speedup", lambda *a: 2.5)
    first = _agent(precision="auto")
    state = first.full_state()
    monkeypatch.setattr(prec, "bf16_probe_speedup", lambda *a: 1.0)  # the probe now says otherwise
    resumed = _agent(precision="auto")
    assert resumed.precision == "fp32"
    resumed.load_full_state(state)
    assert resumed.precision == "bf16" and resumed.precision_choice == first.precision_choice
    legacy = {k: v for k, v in state.items() if k != "precision"}  # a checkpoint of an older version
    again = _agent(precision="auto")
    again.load_full_state(legacy)
    assert again.precision == "fp32"


def test_auto_on_this_machine_is_consistent_with_its_detection():
    """The real detection and, where bf16 is native, the real probe (on this CPU's AMX/AVX-512-BF16, if any)."""
    agent = _agent(precision="auto")
    choice = agent.precision_choice
    if not prec.native_bf16(CPU):
        assert choice.chosen == "fp32" and choice.probe_speedup is None
    else:
        assert choice.probe_speedup is not None and choice.probe_speedup > 0
        assert choice.chosen == ("bf16" if choice.probe_speedup >= prec.PROBE_MIN_SPEEDUP else "fp32")
    assert choice.chosen in choice.reason or choice.chosen == "fp32"


def test_probe_returns_a_positive_ratio_and_consumes_no_global_rng():
    torch.manual_seed(3)
    before = torch.get_rng_state()
    r = prec.bf16_probe_speedup(4, [8], CPU, rows=16, repeats=1)
    assert r > 0 and torch.equal(before, torch.get_rng_state())


def test_cpu_capabilities_read_the_kernel_flags_and_torch_checks(tmp_path, monkeypatch):
    info = tmp_path / "cpuinfo"
    info.write_text(
        "processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: fpu avx2 avx512f amx_tile amx_bf16\n\n"
        "processor\t: 1\nmodel name\t: other\nflags\t\t: fpu\n"
    )
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    caps = prec.cpu_capabilities(info)
    assert caps["model"] == "Test CPU 9000"
    assert caps["flags"] == {
        "avx2": True,
        "avx512f": True,
        "avx512_bf16": False,
        "amx_tile": True,
        "amx_bf16": True,
        "avx512_fp16": False,
    }
    assert (caps["torch_avx512_bf16"], caps["torch_amx_tile"], caps["native_bf16"]) == (False, True, True)
    missing = prec.cpu_capabilities(tmp_path / "absent")
    assert missing["flags"] is None and missing["model"]


def test_bench_machine_record_has_the_cpu_features_and_the_torch_build():
    from metarelabel.experiments.bench import machine

    m = json.loads(json.dumps(machine()))  # JSON-serialisable
    assert m["torch_build"]["version"] == torch.__version__
    assert m["torch_build"]["cuda_available"] is torch.cuda.is_available()
    assert m["torch_build"]["mkldnn"] is torch.backends.mkldnn.is_available()
    caps = m["cpu_capabilities"]
    assert caps["native_bf16"] is prec.native_bf16(CPU)
    assert caps["torch_amx_tile"] is torch.cpu._is_amx_tile_supported()


def test_a_run_says_what_auto_chose_and_records_it_in_meta_json(tmp_path, monkeypatch, capsys):
    from metarelabel.train import train
    from tests.test_config_cli import tiny_config

    monkeypatch.setattr(pearl_mod, "native_bf16", lambda device: True)
    monkeypatch.setattr(prec, "bf16_probe_speedup", lambda *a: 0.8)
    cfg = tiny_config(**{"agent.precision": "auto", "collect.num_iterations": "1"})
    train(cfg, run_dir=tmp_path / "r")
    out = capsys.readouterr().out
    assert "agent.precision=auto: fp32 (bf16 is native but only 0.80x as fast in the probe" in out
    meta = json.loads((tmp_path / "r" / "meta.json").read_text())
    assert meta["agent_precision"] == {
        "requested": "auto",
        "chosen": "fp32",
        "reason": "bf16 is native but only 0.80x as fast in the probe (needs >= 1.2x)",
        "probe_speedup": 0.8,
    }


def test_bench_compare_interleaves_variants_of_one_preset_in_one_process():
    from metarelabel.experiments.bench import compare_steps
    from tests.test_config_cli import TINY

    small = {k: v for k, v in TINY.items() if k.startswith(("collect.", "env.", "agent."))}
    out = compare_steps("point-robot", "fast", [{}, {"agent.fused": "true"}], 3, 1, "cpu", small)
    base, fused = out["variants"]
    assert (out["rounds"], base["overrides"], fused["overrides"]) == (3, {}, {"agent.fused": "true"})
    assert base["speedup_vs_first_median"] == base["paired_speedup_vs_first_median"] == 1.0
    assert fused["grad_step_s_median"] > 0 and fused["speedup_vs_first_median"] > 0
    assert fused["speedup_vs_first_median"] == pytest.approx(base["grad_step_s_median"] / fused["grad_step_s_median"])


def test_bench_cli_passes_each_compare_variant(monkeypatch, capsys):
    import metarelabel.experiments.bench as bench_mod
    from metarelabel.cli import main

    seen = {}
    monkeypatch.setattr(bench_mod, "run_bench", lambda **kw: seen.update(kw) or {"results": []})
    argv = ["bench", "--presets", "fast", "--no-envs", "--compare", "agent.fused=true"]
    assert main([*argv, "--compare", "agent.precision=bf16,agent.net_size=32", "agent.kl_lambda=0.5"]) == 0
    assert seen["compare"] == [{"agent.fused": "true"}, {"agent.precision": "bf16", "agent.net_size": "32"}]
    assert seen["overrides"] == {"agent.kl_lambda": "0.5"}
    assert main(["bench", "--presets", "fast", "--compare", "agent.fused"]) == 2
    assert "not of the form key=value" in capsys.readouterr().err
