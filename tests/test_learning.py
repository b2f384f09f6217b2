"""Learning tests (run in CI): PEARL with dense reward on the point robot must learn to adapt within minutes (in fp32
and bf16), and HTR must explore its way to sparse far goals that PEARL-sparse never reaches.

Reference points for the threshold, dense return over a 20-step episode, mean over the 20 test tasks:
an untrained agent scores about -19; the best task-agnostic policy (no adaptation; found when the latent
collapses) about -15.7. Passing needs the posterior to carry the task.

Calibration of the dense test (fp32, 32 iterations, seeds 0, 1, 2): -7.9, -8.9, -8.3 with the fast preset's
``agent.init=fan_in``. With rlkit's init (the ``paper`` presets' default) the same runs end at -18.3, -17.8, -17.1,
no better than untrained; that is why the ``fast`` presets keep ``fan_in`` (``config/presets_point_robot.py``).
"""

from __future__ import annotations

import os

import pytest
import torch

from metarelabel import apply_overrides, make_config, train
from metarelabel.agents.precision import native_bf16

THRESHOLD = -13.0
ITERS_FAR = 16
# Calibration, 16 iterations, HTR's 100 train / 100 test tasks (the fast preset, agent.init=fan_in): share of the
# 100 train goals reached / test success_any, seeds 0, 1, 2. HTR-SER (K = 0.8): 13% / 9.7%, 16% / 10.3%, 0% / 0%
# (seed 2 reaches no goal within this budget). HTR-EC (K = 0.3, the main job): 26% / 12.3%, 26% / 27.7%,
# 26% / 12%. PEARL-sparse: exactly 0 / 0 in all three. The tests run seed 0; the thresholds are unchanged.
# Before (80 / 20 tasks): HTR-SER 12.5% / 30%, 13.8% / 10%, 6.3% / 20%; HTR-EC 33.8% / 15%, 37.5% / 23%,
# 23.8% / 6.7%. With rlkit's init instead: HTR-SER 9% / 9.7%, 5% / 11%, 0% / 0%; HTR-EC 20% / 8.7%, 33% / 14%,
# 4% / 10.7% (seed 2 would fail the 10% threshold).
HTR_CASES = [("htr-ser", {}, 0.025), ("htr-ec", {"relabel.k": "0.3"}, 0.10)]


# Where the CPU has no native bf16 (no AMX or AVX-512-BF16), torch emulates bf16 matmuls and the `fast` step is about
# 5x slower than fp32 (`metarelabel bench --presets fast --compare agent.precision=bf16`): the bf16 learning run took
# 17 of the suite's 34 minutes on such a machine. There `precision=auto` never chooses bf16, the rounding is bf16's
# as on a native CPU (only the kernels differ), and tests/test_precision.py checks on every CPU that a bf16 step
# follows the fp32 step, so the bf16 learning run is made only where bf16 is native, or with
# METARELABEL_TEST_EMULATED_BF16=1.
_BF16_LEARNING = native_bf16(torch.device("cpu")) or os.environ.get("METARELABEL_TEST_EMULATED_BF16") == "1"


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:agent.precision=bf16")  # emulated (slower) where the CPU has no native bf16
@pytest.mark.parametrize(
    "precision",
    [
        "fp32",
        pytest.param(
            "bf16",
            marks=pytest.mark.skipif(
                not _BF16_LEARNING,
                reason="bf16 is emulated on this CPU (5x slower); set METARELABEL_TEST_EMULATED_BF16=1 to run it",
            ),
        ),
    ],
)
def test_pearl_dense_point_robot_learns(tmp_path, precision):
    """fp32, and the bf16 autocast mode against the same threshold (docs/performance.md)."""
    cfg = make_config("point-robot", preset="fast", seed=0)
    cfg = apply_overrides(
        cfg,
        {
            "agent.precision": precision,
            "collect.num_iterations": "32",
            "eval.every": "100",
            "eval.num_evals": "2",
            "progress_bar": "false",
            "tensorboard": "false",
        },
    )
    result = train(cfg, run_dir=tmp_path / "run", quiet=True)
    ret = result.final_eval["AverageReturn_all_test_tasks"]
    first = result.final_eval["eval_test/return_first"]
    assert ret > THRESHOLD, f"test return {ret:.2f} <= {THRESHOLD}"
    # adaptation, not just a better task-agnostic policy: the last trajectory beats the prior-z first one
    assert ret > first + 1.0, f"no adaptation: last {ret:.2f} vs first {first:.2f}"


def _far_goal(algo: str, seed: int, iterations: int):
    """The far-goal sparse point robot (goals at radius 1.5: 20,000 random episodes never reach one), fast preset."""
    cfg = make_config("point-robot-far", preset="fast", algo=algo, seed=seed)
    return apply_overrides(
        cfg,
        {
            "collect.num_iterations": str(iterations),
            "eval.every": "1000",
            "eval.num_evals": "3",
            "progress_bar": "false",
            "tensorboard": "false",
        },
    )


def _final(algo: str, tmp_path, **overrides: str) -> tuple[dict[str, float], dict[str, str]]:
    """Train on the far-goal setting; the final evaluation and the last progress.csv row."""
    import csv

    cfg = apply_overrides(_far_goal(algo, 0, ITERS_FAR), overrides)
    res = train(cfg, run_dir=tmp_path / algo, quiet=True)
    with (res.run_dir / "progress.csv").open() as f:
        return res.final_eval, list(csv.DictReader(f))[-1]


@pytest.mark.slow
def test_pearl_sparse_never_reaches_a_far_goal(tmp_path):
    """Without reward PEARL-sparse has nothing to learn from: no train goal is ever reached, no test goal found."""
    final, last = _final("pearl", tmp_path)
    assert float(last["collect/train_tasks_found"]) == 0.0
    assert final["eval_test/success_any"] == 0.0


@pytest.mark.slow
@pytest.mark.parametrize(("algo", "overrides", "found_threshold"), HTR_CASES)
def test_htr_finds_far_goals_that_pearl_sparse_never_reaches(tmp_path, algo, overrides, found_threshold):
    """Same budget as above, sparse reward only. HTR learns from hindsight goals to travel, reaches a share of the
    true train goals during meta-training, and finds held-out goals in adaptation."""
    final, last = _final(algo, tmp_path, **overrides)
    found = float(last["collect/train_tasks_found"])
    assert found >= found_threshold, f"{algo} reached {found:.1%} of the train goals (< {found_threshold:.0%})"
    assert final["eval_test/success_any"] > 0.0, f"{algo} found no held-out goal in adaptation"


@pytest.mark.slow
def test_drat_does_not_do_worse_than_pearl_on_the_dense_dynamics_family(tmp_path):
    """DRaT's dense family (point-robot-params ``dense-fast``: one goal, mass and damping vary), 5 iterations x 150
    gradient steps, seed 0: DRaT's final test return is at least PEARL's, and it adapts (the last trajectory beats
    the prior-z first one).

    Calibration (scripts/probe_drat_truncation.sh, the same budget; final test return, seeds 0/1/2): PEARL -11.3 /
    -10.0 / -8.6, DRaT -5.9 / -7.6 / -5.3 (first trajectory -12.6 / -9.4 / -8.9); DRaT with the paper's
    untruncated policy ratio -13.1 / -22.0 / -28.6. The test runs seed 0, where the gap is largest (5.5)."""
    returns = {}
    for algo in ("pearl", "drat-trunc"):
        cfg = make_config("point-robot-params", preset="dense-fast", algo=algo, seed=0)
        cfg = apply_overrides(
            cfg,
            {
                "collect.num_iterations": "5",
                "collect.num_train_steps_per_itr": "150",
                "eval.every": "100",
                "eval.num_evals": "1",
                "env.n_test_tasks": "10",
                "progress_bar": "false",
                "tensorboard": "false",
                "device": "cpu",
            },
        )
        final = train(cfg, run_dir=tmp_path / algo, quiet=True).final_eval
        returns[algo] = (final["AverageReturn_all_test_tasks"], final["eval_test/return_first"])
    (drat, drat_first), (pearl, _) = returns["drat-trunc"], returns["pearl"]
    assert drat >= pearl, f"DRaT {drat:.2f} < PEARL {pearl:.2f}"
    assert drat > drat_first + 1.0, f"DRaT does not adapt: last {drat:.2f} vs first {drat_first:.2f}"
