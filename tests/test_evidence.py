"""Evidence pages (scripts/evidence.py): every committed page is what its committed data gives, a page's numbers
and verdicts are computed from the data as stated, bad specs are refused in one line, and ``collect`` summarises
real runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from metarelabel.experiments.claims import judge
from metarelabel.experiments.stats import aggregate_estimates
from tests.test_config_cli import tiny_config
from tests.test_scripts import _script

ev = _script("evidence")


def test_every_committed_evidence_page_is_what_its_data_gives():
    pages = ev.pages()
    assert pages, "no evidence page under docs/results/*/page.toml"
    problems = ev.check()
    assert not problems, "\n".join(problems) + "\nregenerate: scripts/evidence.py render docs/results/<page>"


SPEC = """
title = "T"
command = "true"
setting = "S"
num_evals = 2
[[metrics]]
key = "success_last"
progress = "eval_test/success_last"
title = "success"
percent = true
[[groups]]
key = "a"
label = "A"
runs = "{runs_a}"
[[groups]]
key = "b"
label = "B"
runs = "{runs_b}"
[[claims]]
text = "A above B"
source = "here"
x = "a"
y = "b"
kind = "better"
metric = "success_last"
"""


def _fabricate(page: Path, key: str, finals: list[float], curve_tail: float | None = None) -> None:
    for seed, final in enumerate(finals):
        d = page / "data" / key / f"s{seed}"
        d.mkdir(parents=True)
        (d / "config.json").write_text(
            json.dumps({"seed": seed, "collect": {"num_iterations": 40, "num_train_steps_per_itr": 10}})
        )
        level = final if curve_tail is None else curve_tail
        curve = np.r_[np.full(32, level), np.full(8, level)] if curve_tail is None else np.linspace(0, level, 40)
        rows = ["Iteration,Number of env steps total,Number of train steps total,time/total_s,eval_test/success_last"]
        wall = 6.0 * (1 + 0.25 * seed)  # seconds per iteration: 4 to 8 min per run
        rows += [f"{i},{100 * (i + 1)},{10 * (i + 1)},{wall * (i + 1)},{curve[i]}" for i in range(40)]
        (d / "progress.csv").write_text("\n".join(rows) + "\n")
        per_task = [final - 0.01, final + 0.01]  # two test tasks, mean = final
        (d / "reeval.json").write_text(json.dumps({"per_task": {"success_last": per_task}}))
    (page / "data" / "machine.json").write_text(json.dumps({"torch": "t", "platform": "p", "cpu_capabilities": {}}))


def test_render_computes_the_page_from_the_data(tmp_path):
    page = tmp_path / "p"
    page.mkdir()
    (page / "page.toml").write_text(SPEC.format(runs_a="x", runs_b="y"))
    a, b = [0.10, 0.12, 0.08, 0.11, 0.09], [0.02, 0.0, 0.03, 0.01, 0.04]
    _fabricate(page, "a", a)
    _fabricate(page, "b", b)
    text = ev.render(ev.load_spec(page), figures=False)
    est = aggregate_estimates({"a": np.array(a)})["a"]["mean"]
    assert "| A | 5 | " in text and f"{est[0]:.1%} [{est[1]:.1%}, {est[2]:.1%}]" in text
    assert "| B | success | 2.0% | 0.0% | 3.0% | 1.0% | 4.0% |" in text  # per seed, in seed order
    v = judge("better", a, b, True)
    assert v.verdict == "holds" and f"{v.poi[0]:.2f} [{v.poi[1]:.2f}, {v.poi[2]:.2f}] | **holds**" in text
    assert "| 40 iterations x 10 gradient steps = 400 gradient steps, 4,000 env steps | 4.0-8.0 |" in text


def test_a_baseline_that_has_not_converged_leaves_the_claim_untested(tmp_path):
    page = tmp_path / "p"
    page.mkdir()
    (page / "page.toml").write_text(SPEC.format(runs_a="x", runs_b="y"))
    _fabricate(page, "a", [0.10, 0.12, 0.08, 0.11, 0.09])
    _fabricate(page, "b", [0.02, 0.0, 0.03, 0.01, 0.04], curve_tail=0.5)  # still rising at the end
    text = ev.render(ev.load_spec(page), figures=False)
    step = 0.5 / 39  # linspace(0, 0.5, 40): windows of 4 evaluations, 4 steps apart
    tol = max(0.05 * step * 37.5, 2 * np.sqrt(2 * np.var(np.arange(4) * step, ddof=1) / 4))
    assert f"| B | no: s0 (change +{4 * step:.3f} > {tol:.3f}), s1 (" in text
    assert "**not tested** | the baseline has not converged |" in text


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.replace('kind = "better"', 'kind = "better"\nwho = 1'), r"unknown \['who'\]"),
        (lambda s: s.replace('\ny = "b"', '\ny = "c"'), r"claims\[0\]\.y must be a group key"),
        (lambda s: s.replace('key = "success_last"', 'key = "iqm"', 1), r"metrics\[0\]\.key must be one of"),
        (lambda s: s.replace('key = "b"', 'key = "a"'), "group keys must be distinct"),
        (lambda s: s.replace('title = "T"\n', ""), r"missing \['title'\]"),
    ],
)
def test_bad_specs_are_refused_with_what_is_wrong(tmp_path, edit, message):
    (tmp_path / "page.toml").write_text(edit(SPEC.format(runs_a="x", runs_b="y")))
    with pytest.raises(ev.EvidenceError, match=message):
        ev.load_spec(tmp_path)


def test_missing_data_is_one_line_with_the_command(tmp_path, capsys):
    (tmp_path / "page.toml").write_text(SPEC.format(runs_a="x", runs_b="y"))
    assert ev.main(["render", str(tmp_path)]) == 2
    assert "no data for group 'a'; run `scripts/evidence.py collect" in capsys.readouterr().err


def test_collect_summarises_finished_runs(tmp_path):
    from metarelabel.api import load_run
    from metarelabel.train import train

    runs = tmp_path / "runs"
    for seed in (0, 1):
        train(tiny_config(seed=str(seed), tensorboard="false"), run_dir=runs / f"s{seed}", quiet=True)
    page = tmp_path / "p"
    page.mkdir()
    (page / "page.toml").write_text(SPEC.format(runs_a=runs, runs_b=runs))
    ev.collect(ev.load_spec(page))
    s1 = page / "data" / "a" / "s1"
    assert sorted(p.name for p in s1.iterdir()) == ["config.json", "progress.csv", "reeval.json"]
    assert json.loads((s1 / "config.json").read_text()) == json.loads((runs / "s1" / "config.json").read_text())
    reeval = json.loads((s1 / "reeval.json").read_text())
    res = load_run(runs / "s1").evaluate(num_evals=2)["test"]
    assert reeval["num_evals"] == 2 and len(reeval["per_task"]["success_last"]) == res.returns.shape[0]
    assert np.allclose(reeval["per_task"]["return_last"], res.last_return.mean(axis=1), atol=1e-6)
    assert np.allclose(reeval["per_task"]["success_any"], res.any_success.mean(axis=1))
    header = (s1 / "progress.csv").read_text().splitlines()[0]
    assert header.split(",") == [*ev.BASE_COLUMNS, "eval_test/success_last"]
    assert not (page / "data.tmp").exists()


def test_a_window_metric_is_the_mean_of_the_runs_own_evaluations_in_that_share_of_training(tmp_path):
    page = tmp_path / "p"
    page.mkdir()
    spec = SPEC.format(runs_a="x", runs_b="y").replace(
        '[[groups]]\nkey = "a"',
        '[[metrics]]\nkey = "early"\nprogress = "eval_test/success_last"\ntitle = "early"\nwindow = [0.0, 0.25]\n'
        '[[groups]]\nkey = "a"',
    )
    (page / "page.toml").write_text(spec)
    _fabricate(page, "a", [0.1] * 5, curve_tail=0.39)  # curve = linspace(0, 0.39, 40): 0.01 per iteration
    _fabricate(page, "b", [0.0] * 5)
    s = ev.load_spec(page)
    runs = ev.load_data(s)["a"]
    assert runs[0].score(s.metric("early")) == pytest.approx(np.mean(np.arange(10) * 0.01))  # iterations 0-9 of 40
    assert runs[0].score(s.metric("success_last")) == pytest.approx(0.1)  # the re-evaluation, not the curve
    assert "over the iterations in [0%, 25%] of its training" in ev.render(s, figures=False)
    (page / "page.toml").write_text(spec.replace("window = [0.0, 0.25]", "window = [0.5, 0.25]"))
    with pytest.raises(ev.EvidenceError, match=r"window must be \[a, b\] with 0 <= a < b <= 1"):
        ev.load_spec(page)


def test_collect_without_runs_is_one_line_and_keeps_the_committed_data(tmp_path, capsys):
    page = tmp_path / "p"
    page.mkdir()
    (page / "page.toml").write_text(SPEC.format(runs_a=tmp_path / "none", runs_b=tmp_path / "none"))
    _fabricate(page, "a", [0.1] * 5)
    before = sorted(p.relative_to(page) for p in page.rglob("*"))
    assert ev.main(["collect", str(page)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such directory" in err[0] and "run the page's command first" in err[0]
    assert sorted(p.relative_to(page) for p in page.rglob("*")) == before  # nothing staged left, nothing replaced
