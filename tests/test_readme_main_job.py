"""The README's main-job block is what `scripts/readme_main_job.py run` committed: the README shows the printed
table verbatim, and the printed table is what the committed evaluation gives through `train`'s own formatter."""

from __future__ import annotations

import json

import numpy as np
import pytest

from metarelabel.evaluate import AdaptationResult
from tests.test_scripts import _script

mj = _script("readme_main_job")


def test_readme_block_is_the_committed_output():
    readme = mj.README.read_text(encoding="utf-8")
    assert mj.readme_block(readme) == mj.block(), "rerun: .venv/bin/python scripts/readme_main_job.py readme"


def test_printed_table_is_what_the_committed_evaluation_gives():
    printed = mj.printed_output().splitlines()
    rebuilt = mj.table_from_data().splitlines()
    assert printed[-len(rebuilt) :] == rebuilt


def test_the_committed_run_is_the_main_job():
    from metarelabel.cli import MAIN_JOB

    family, algo, _ = MAIN_JOB
    ev = json.loads((mj.OUT / "eval.json").read_text())
    assert set(ev["returns"]) == {"test", "train"} and ev["protocol"]["eval_reward"] == "sparse"
    assert len(ev["returns"]["test"]) == 100  # HTR's 100 test tasks
    assert mj.PLACEHOLDER.startswith(f"runs/{family}/{algo}/")


def test_adaptation_result_round_trips_through_json():
    rng = np.random.default_rng(0)
    played = np.ones((3, 2, 4), bool)
    played[1, 0, 3] = False  # one run played 3 trajectories
    ret = np.where(played, rng.normal(size=played.shape), np.nan)
    res = AdaptationResult(ret, (rng.random(played.shape) < 0.5) & played, played, 3)
    d = res.to_json()
    back = AdaptationResult.from_json(d["returns"], d["success"], 3)
    assert np.array_equal(back.played, res.played) and np.array_equal(back.success, res.success)
    assert np.allclose(back.returns, res.returns, equal_nan=True)
    assert np.allclose(back.last_return, res.last_return) and np.allclose(back.curve, res.curve)
    with pytest.raises(ValueError, match="n_nominal"):
        AdaptationResult.from_json(d["returns"], d["success"], 4)


def test_the_readmes_refusal_examples_exit_2_with_one_line(tmp_path, capsys):
    """The README's "Bad input" paragraph: each `--algo ...` example it gives is refused before any work."""
    import re
    import shlex

    from metarelabel.cli import main

    text = mj.README.read_text(encoding="utf-8")
    para = text[text.index("Bad input prints one line") :].split("\n\n", 1)[0]
    examples = re.findall(r"`(--algo [^`]+)`", para)
    assert len(examples) == 2, examples
    for ex in examples:
        assert main(["train", *shlex.split(ex), "--run-dir", str(tmp_path / "run")]) == 2, ex
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("metarelabel: error: "), (ex, err)
        assert not (tmp_path / "run").exists(), ex
