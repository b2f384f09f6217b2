"""``agent.precision=auto`` (agents/precision.py) and the machine record of ``metarelabel bench``.

Both branches of the native check are monkeypatched; one test runs the real detection and probe on this machine.
"""

from __future__ import annotations

import json
import locale
import os
import time
import warnings

import pytest
import torch

import metarelabel.agents.pearl as pearl_mod
import metarelabel.agents.precision as prec
from metarelabel.agents import networks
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


# --- the detection, field by field -------------------------------------------------------------------------------

CUDA = torch.device("cuda")  # only a name here: every test that uses it fakes torch.cuda's answers


def test_native_bf16_asks_torch_for_the_devices_type(monkeypatch):
    # a GPU before sm_80 emulates bf16: is_bf16_supported() is True only where emulation counts
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: including_emulation)
    assert prec.native_bf16(CUDA) is False
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: True)  # sm_80+
    assert prec.native_bf16(CUDA) is True
    for avx512_bf16, amx_tile in ((False, False), (True, False), (False, True), (True, True)):
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda v=avx512_bf16: v)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda v=amx_tile: v)
        assert prec.native_bf16(CPU) is (avx512_bf16 or amx_tile)
    assert prec.native_bf16(torch.device("meta")) is False  # any other device: not native
    assert prec.native_bf16(torch.device("mps")) is False


def _cpuinfo_file(tmp_path, text: str | bytes):
    p = tmp_path / "cpuinfo"
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text)
    return p


def test_cpuinfo_is_the_first_processors_model_and_flags_in_either_order(tmp_path):
    model_first = (
        "processor\t: 0\nmodel name\t: Test CPU\nflags\t\t: fpu avx2\n\n"
        "processor\t: 1\nmodel name\t: B\nflags\t\t: sse\n"
    )
    assert prec._cpuinfo(_cpuinfo_file(tmp_path, model_first)) == ("Test CPU", {"fpu", "avx2"})
    # flags before the model name, a colon inside the model name, another line ahead of both
    flags_first = (
        "processor\t: 0\nvendor_id\t: TestVendor\nflags\t\t: fpu  avx2\tamx_tile\nmodel name\t: Test CPU @ 2.0GHz: r3\n"
        "\nprocessor\t: 1\nmodel name\t: other\nflags\t\t: sse\n"
    )
    assert prec._cpuinfo(_cpuinfo_file(tmp_path, flags_first)) == ("Test CPU @ 2.0GHz: r3", {"fpu", "avx2", "amx_tile"})
    # an ARM kernel names neither (it has "Features"): nothing is taken from the other lines
    arm = "processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd\nCPU implementer\t: 0x41\n"
    assert prec._cpuinfo(_cpuinfo_file(tmp_path, arm)) == (None, None)
    assert prec._cpuinfo(tmp_path / "absent") == (None, None)
    assert prec._cpuinfo(tmp_path) == (None, None)  # a directory: an OSError too


def test_cpuinfo_is_read_as_utf8_whatever_the_locale_and_bad_bytes_are_replaced(tmp_path):
    p = _cpuinfo_file(tmp_path, b"model name\t: Caf\xc3\xa9 \xff CPU\nflags\t\t: fpu\n")
    old = locale.setlocale(locale.LC_CTYPE)
    try:
        locale.setlocale(locale.LC_CTYPE, "C")  # ASCII: a read in the locale's encoding would garble the e-acute
        got = prec._cpuinfo(p)
    finally:
        locale.setlocale(locale.LC_CTYPE, old)
    assert got == ("Caf\u00e9 \ufffd CPU", {"fpu"})


def test_cpu_capabilities_has_each_field_from_its_source(tmp_path, monkeypatch):
    info = _cpuinfo_file(tmp_path, "processor\t: 0\nmodel name\t: Test CPU\nflags\t\t: avx2 avx512_bf16 avx512_fp16\n")
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "TEST_ISA")
    monkeypatch.setattr(os, "cpu_count", lambda: 77)
    assert prec.cpu_capabilities(info) == {
        "model": "Test CPU",
        "logical_cpus": 77,
        "torch_avx512_bf16": True,
        "torch_amx_tile": False,
        "torch_cpu_capability": "TEST_ISA",
        "flags": {
            "avx2": True,
            "avx512f": False,
            "avx512_bf16": True,
            "amx_tile": False,
            "amx_bf16": False,
            "avx512_fp16": True,
        },
        "native_bf16": True,
    }


def _fake_torch_libs(monkeypatch, available: bool) -> None:
    for lib in (torch.backends.mkldnn, torch.backends.mkl, torch.backends.openmp):
        monkeypatch.setattr(lib, "is_available", lambda: available)


def test_torch_build_with_a_gpu_names_device_0_and_its_native_bf16(monkeypatch):
    _fake_torch_libs(monkeypatch, True)
    monkeypatch.setattr(torch.version, "cuda", "12.8")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: f"Test GPU {device}")
    # a GPU before sm_80: bf16 only emulated
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: including_emulation)
    assert prec.torch_build() == {
        "version": torch.__version__,
        "mkldnn": True,
        "mkl": True,
        "openmp": True,
        "cuda_built": "12.8",
        "cuda_available": True,
        "cuda_device": "Test GPU 0",
        "cuda_bf16_native": False,
    }


def _not_asked(*a, **k):
    raise AssertionError("asked of a GPU that is not there")


def test_torch_build_without_a_gpu_asks_nothing_of_cuda(monkeypatch):
    _fake_torch_libs(monkeypatch, False)
    monkeypatch.setattr(torch.version, "cuda", None)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "get_device_name", _not_asked)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", _not_asked)
    assert prec.torch_build() == {
        "version": torch.__version__,
        "mkldnn": False,
        "mkl": False,
        "openmp": False,
        "cuda_built": None,
        "cuda_available": False,
        "cuda_device": None,
        "cuda_bf16_native": None,
    }


# --- resolve_precision: the record it makes ------------------------------------------------------------------------

NOT_NATIVE = "bf16 is not native on {} here (no AMX/AVX-512-BF16, or a GPU before sm_80)"


def test_resolve_precision_records_why_without_a_probe(monkeypatch):
    monkeypatch.setattr(prec, "bf16_probe_speedup", _no_probe)
    for p in ("fp32", "bf16"):
        assert prec.resolve_precision(p, CPU, 4, [8]) == prec.PrecisionChoice(p, p, "as configured", None)
    for device in (CPU, CUDA):
        assert prec.resolve_precision("auto", device, 4, [8], native=False) == prec.PrecisionChoice(
            "auto", "fp32", NOT_NATIVE.format(device.type), None
        )
    asked = []
    monkeypatch.setattr(prec, "native_bf16", lambda device: asked.append(device) or False)
    assert prec.resolve_precision("auto", CPU, 4, [8]).reason == NOT_NATIVE.format("cpu")
    assert asked == [CPU]  # native left out: asked of the device


@pytest.mark.parametrize(
    ("speedup", "chosen", "reason", "kept"),
    [
        (1.23456, "bf16", "bf16 is native and 1.23x faster in the probe", 1.235),
        (prec.PROBE_MIN_SPEEDUP, "bf16", "bf16 is native and 1.20x faster in the probe", 1.2),
        (1.1999, "fp32", "bf16 is native but only 1.20x as fast in the probe (needs >= 1.2x)", 1.2),
        (0.87654, "fp32", "bf16 is native but only 0.88x as fast in the probe (needs >= 1.2x)", 0.877),
    ],
)
def test_resolve_precision_with_native_bf16_records_the_probe(monkeypatch, speedup, chosen, reason, kept):
    seen = []
    monkeypatch.setattr(prec, "bf16_probe_speedup", lambda *a: seen.append(a) or speedup)
    monkeypatch.setattr(prec, "native_bf16", lambda device: True)  # used where native is left out
    for native in (True, None):
        assert prec.resolve_precision("auto", CPU, 6, [16, 16], native=native) == prec.PrecisionChoice(
            "auto", chosen, reason, kept
        )
    assert seen == [(6, [16, 16], CPU)] * 2


# --- the probe ---------------------------------------------------------------------------------------------------


def _spy_mlp(monkeypatch) -> dict[str, list]:
    """The probe's MLP, recording each net built, where it is moved (it stays put) and what each forward sees."""
    rec: dict[str, list] = {"nets": [], "moved": [], "calls": []}
    real = networks.MLP

    class Spy(real):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            rec["nets"].append(self)

        def to(self, device):
            rec["moved"].append(device)
            return self

        def forward(self, x):
            on = torch.is_autocast_enabled("cpu")
            rec["calls"].append((x, on, torch.get_autocast_dtype("cpu") if on else None))
            return super().forward(x)

    monkeypatch.setattr(networks, "MLP", Spy)
    return rec


class _Clock:
    """``time.perf_counter`` whose k-th pair of readings is ``durations[k]`` apart; it fails if read once more."""

    def __init__(self, durations: list[float], log: list | None = None):
        self.readings = [t for k, d in enumerate(durations) for t in (100.0 * (k + 1), 100.0 * (k + 1) + d)]
        self.reads = 0
        self.log = log

    def __call__(self) -> float:
        if self.log is not None:
            self.log.append("clock")
        self.reads += 1
        return self.readings[self.reads - 1]


def test_probe_warms_each_precision_twice_then_divides_the_best_fp32_by_the_best_bf16(monkeypatch):
    rec = _spy_mlp(monkeypatch)
    warm = [0.25] * 4  # faster than any timed run: counted in the best, they would decide the result
    fp32, bf16 = [6.0, 3.0, 4.0], [2.0, 1.5, 2.5]  # best 3 / 1.5 = 2 (first 3, last 1.6, worst 2.4)
    clock = _Clock(warm + [d for pair in zip(fp32, bf16, strict=True) for d in pair])
    monkeypatch.setattr(time, "perf_counter", clock)
    assert prec.bf16_probe_speedup(3, [4], CPU, rows=8, repeats=3) == 2.0
    assert clock.reads == len(clock.readings)
    # warm-up fp32, bf16, fp32, bf16; then each repeat fp32 then bf16 (bf16 is bf16 autocast, fp32 no autocast)
    precisions = [None if not on else dtype for _, on, dtype in rec["calls"]]
    assert precisions == [None, torch.bfloat16] * 2 + [None, torch.bfloat16] * 3


def test_probe_asks_for_bf16_whatever_the_autocast_default(monkeypatch):
    """CUDA's autocast default is fp16; here the CPU's is set to it for the duration of the probe."""
    rec = _spy_mlp(monkeypatch)
    before = torch.get_autocast_dtype("cpu")
    torch.set_autocast_dtype("cpu", torch.float16)
    try:
        prec.bf16_probe_speedup(3, [4], CPU, rows=8, repeats=1)
    finally:
        torch.set_autocast_dtype("cpu", before)
    assert [dtype for _, on, dtype in rec["calls"] if on] == [torch.bfloat16] * 3


def test_probe_net_and_batch_are_its_own_seeded_fan_in_mlp_of_the_given_shape(monkeypatch):
    real = networks.MLP
    rec = _spy_mlp(monkeypatch)
    torch.manual_seed(3)
    before = torch.get_rng_state()
    prec.bf16_probe_speedup(3, [5, 7], CPU, rows=6, repeats=1)
    assert torch.equal(before, torch.get_rng_state())
    (net,) = rec["nets"]
    assert rec["moved"] == [CPU]
    assert [tuple(lin.weight.shape) for lin in (*net.hidden, net.out)] == [(5, 3), (7, 5), (1, 7)]
    # a generator seeded 0 draws the net (fan_in bounds 1/sqrt(in), not rlkit's 1/sqrt(out)), then the batch
    gen = torch.Generator().manual_seed(0)
    ref = real(3, 1, [5, 7], gen, init="fan_in")
    x = torch.randn(6, 3, generator=gen)
    for (name, p), (ref_name, q) in zip(net.named_parameters(), ref.named_parameters(), strict=True):
        assert name == ref_name and torch.equal(p, q), name
    assert len(rec["calls"]) == 6 and all(torch.equal(seen, x) for seen, _, _ in rec["calls"])


def test_probe_forks_the_cpu_rng_only(monkeypatch):
    """Forking every GPU's RNG too would initialise each GPU of a multi-GPU host (and warn)."""

    def no_gpu_rng(*a, **k):
        raise AssertionError("a GPU's RNG state was read")

    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "get_rng_state", no_gpu_rng)
    assert prec.bf16_probe_speedup(3, [4], CPU, rows=8, repeats=1) > 0


def test_probe_on_cuda_moves_net_and_batch_there_and_synchronises_before_each_clock_read(monkeypatch):
    """torch.cuda is faked: the net and batch stay on the CPU, the synchronisations and clock reads are logged."""
    rec = _spy_mlp(monkeypatch)
    on_cuda: list[torch.Tensor] = []
    real_to = torch.Tensor.to

    def to(self, *a, **k):
        if a and isinstance(a[0], torch.device) and a[0].type == "cuda":
            on_cuda.append(self)
            return self
        return real_to(self, *a, **k)

    log: list = []
    monkeypatch.setattr(torch.Tensor, "to", to)
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: log.append(("sync", device)))
    monkeypatch.setattr(time, "perf_counter", _Clock([1.0] * 8, log))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # autocast on "cuda" without CUDA disables itself with a warning
        assert prec.bf16_probe_speedup(3, [4], CUDA, rows=8, repeats=2) == 1.0
    assert log == [("sync", CUDA), "clock", ("sync", CUDA), "clock"] * 8
    assert rec["moved"] == [CUDA]
    assert len(rec["calls"]) == 8 and all(any(x is t for t in on_cuda) for x, _, _ in rec["calls"])


def test_a_bf16_step_follows_the_fp32_step_to_bf16_rounding():
    """``precision=bf16`` changes the arithmetic, not the step: from identical agents, batch and generator state,
    one bf16 step gives the fp32 step's diagnostics to bf16 rounding (measured: relative differences of 1e-7 to
    3e-3) and moves the parameters the same way (the updates' cosine 0.998), yet not bit for bit (autocast ran).
    It runs on every CPU (emulated bf16 is slower, not different), also where the bf16 learning test does not."""
    cfg = {"latent_dim": 2, "net_size": 32, "n_layers": 2, "encoder_hidden": (32, 32)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the emulated-bf16 warning where the CPU has no native bf16
        agents = {
            p: PearlAgent(2, 1, AgentConfig(precision=p, **cfg), CPU, torch.Generator().manual_seed(0))
            for p in ("fp32", "bf16")
        }
        before = {k: [p.detach().clone() for p in a.parameters()] for k, a in agents.items()}
        out = {k: a.update(_meta(4, 32, 0), torch.Generator().manual_seed(1)) for k, a in agents.items()}
    assert agents["bf16"].precision == "bf16" and agents["fp32"].precision == "fp32"
    for b, f in zip(before["bf16"], before["fp32"], strict=True):
        assert torch.equal(b, f)
    keys = sorted(out["fp32"])
    assert keys == sorted(out["bf16"]) and keys
    for k in keys:
        assert float(out["bf16"][k]) == pytest.approx(float(out["fp32"][k]), rel=1e-2, abs=1e-4), k
    assert any(float(out["bf16"][k]) != float(out["fp32"][k]) for k in keys), "the bf16 step ran in fp32"
    deltas = {
        k: torch.cat([(p.detach() - p0).flatten() for p, p0 in zip(a.parameters(), before[k], strict=True)])
        for k, a in agents.items()
    }
    assert deltas["fp32"].abs().max() > 0
    assert torch.nn.functional.cosine_similarity(deltas["fp32"], deltas["bf16"], dim=0) > 0.99
