"""The GPU check command (experiments/gpu_check.py), run on CPU with a tiny budget: its logic is device-agnostic."""

from __future__ import annotations

import json

import pytest
import torch

import metarelabel.experiments.gpu_check as gc
from tests.test_config_cli import TINY


def test_gpu_check_on_cpu_writes_one_json_with_bench_and_learning_run(tmp_path, monkeypatch):
    calls = []

    def fake_bench(presets, steps, device, envs, overrides):  # the bench itself is tested in test_config_cli
        calls.append((tuple(presets), steps, device, envs, overrides["agent.precision"], overrides.get("agent.fused")))
        assert overrides.get("agent.compile", "false") == ("true" if len(calls) == 3 else "false")
        return {
            "results": [
                {"preset": p, "device": device, "precision_requested": overrides["agent.precision"]} for p in presets
            ]
        }

    monkeypatch.setattr("metarelabel.experiments.bench.run_bench", fake_bench)
    seeds = []
    monkeypatch.setattr(
        "metarelabel.experiments.bench_seeds.run_seed_bench",
        lambda sizes, steps, device: seeds.append((sizes, steps, device)) or {"results": sizes},
    )
    monkeypatch.setattr("metarelabel.agents.precision.native_bf16", lambda device: True)
    out = tmp_path / "sub" / "check.json"
    tiny = [f"{k}={v}" for k, v in TINY.items() if k != "collect.num_iterations"]
    assert (
        gc.main(
            [
                "--device",
                "cpu",
                "--out",
                str(out),
                "--presets",
                "fast",
                "--bench-steps",
                "1",
                "--iterations",
                "2",
                *tiny,
            ]
        )
        == 0
    )
    got = json.loads(out.read_text())
    assert got["device"] == "cpu"
    # fp32, native bf16 and auto, side by side in one command, on the one device
    assert calls == [
        (("fast",), 1, "cpu", False, p, f)
        for p, f in (("fp32", None), ("fp32", "true"), ("fp32", None), ("bf16", None), ("auto", None))
    ]
    assert list(got["bench"]) == ["fp32", "fp32_fused", "fp32_compiled", "bf16", "auto"]
    assert seeds == [([1, 2, 5, 10], 1, "cpu")] and got["seed_batch"] == {"results": [1, 2, 5, 10]}
    run = got["learning_run"]
    assert run["iterations"] == 2 and run["wall_s"] > 0
    assert run["config_overrides"]["device"] == "cpu" and run["config_overrides"]["agent.net_size"] == "16"
    assert run["agent_precision"]["chosen"] == "fp32"
    assert "AverageReturn_all_test_tasks" in run["final_eval"]
    assert got["machine"]["torch_build"]["version"] == torch.__version__


def test_gpu_check_without_native_bf16_benches_fp32_and_auto_only(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(
        "metarelabel.experiments.bench.run_bench",
        lambda presets, steps, device, envs, overrides: seen.append(overrides["agent.precision"]) or {"results": []},
    )
    monkeypatch.setattr("metarelabel.agents.precision.native_bf16", lambda device: False)
    monkeypatch.setattr(gc, "learning_run", lambda *a: {"stub": True})
    result = gc.run_check("cpu", ("fast",), 1, 1, seed_sizes=())
    assert seen == ["fp32", "fp32", "fp32", "auto"]
    assert list(result["bench"]) == ["fp32", "fp32_fused", "fp32_compiled", "auto"]
    assert result["learning_run"] == {"stub": True} and result["seed_batch"] is None


def test_gpu_check_records_a_missing_compiler_and_goes_on(monkeypatch):
    from metarelabel.config.schema import ConfigError

    def bench(presets, steps, device, envs, overrides):
        assert overrides.get("agent.compile") != "true", "no bench of a variant the device cannot run"
        return {"results": [overrides["agent.precision"]]}

    def no_compiler(device):
        raise ConfigError("agent.compile: torch.compile on the CPU needs a C++ compiler and none was found")

    monkeypatch.setattr("metarelabel.experiments.bench.run_bench", bench)
    monkeypatch.setattr("metarelabel.agents.fused.check_compile", no_compiler)
    monkeypatch.setattr("metarelabel.agents.precision.native_bf16", lambda device: False)
    monkeypatch.setattr(gc, "learning_run", lambda *a: {"stub": True})
    result = gc.run_check("cpu", ("fast",), 1, 1, seed_sizes=())
    assert result["bench"]["fp32_compiled"] == {
        "error": "agent.compile: torch.compile on the CPU needs a C++ compiler and none was found"
    }
    assert result["bench"]["auto"] == ["auto"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message where there is no GPU")
def test_gpu_check_without_a_gpu_is_a_one_line_error(tmp_path, capsys):
    assert gc.main(["--device", "cuda", "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: device 'cuda' requested but CUDA is not available") and err.count("\n") == 1
    assert not (tmp_path / "x.json").exists()
    assert gc.main(["--device", "cpu", "--bench-steps", "0", "--out", str(tmp_path / "x.json")]) == 2
