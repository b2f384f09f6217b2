"""The mutant guard in the suite: every curated mutant of the numeric core (``tests/mutants/core.toml``) must make
the fast tests of its module fail. See ``tests/mutants/guard.py`` and ``docs/testing.md``."""

from __future__ import annotations

import pytest

from tests.mutants import guard

MUTANTS = guard.load()


def test_the_mutant_list_is_current():
    """Every original snippet occurs exactly once in its file (a refactor that moves a line must update the list),
    the test files exist, and there are at least the 30 mutants the guard promises."""
    assert guard.problems(MUTANTS) == []
    assert len(MUTANTS) >= 30


def test_a_worker_that_dies_is_reported_with_its_error(tmp_path):
    """A worker that cannot apply its mutant (here: no package copy) ends the run with its traceback, not silently."""
    with pytest.raises(RuntimeError, match=r"forked workers failed on \['" + MUTANTS[0].id + r"'\][\s\S]*No such file"):
        guard.run_parallel(MUTANTS[:1], [tmp_path / "missing"])


def test_a_copy_that_is_not_imported_stops_the_run(monkeypatch):
    """If the subprocess would import another package than the mutated copy, no mutant is run (none could fail)."""
    monkeypatch.setattr(guard, "imported_from", lambda src: "/elsewhere/metarelabel/__init__.py")
    monkeypatch.setattr(guard, "run_parallel", lambda *a: pytest.fail("mutants ran on a copy that is not imported"))
    with pytest.raises(guard.CopyNotImported, match="is not what gets imported"):
        guard.run_all(MUTANTS[:1])


@pytest.fixture(scope="module")
def outcomes(request: pytest.FixtureRequest) -> dict[str, guard.Outcome]:
    """Run the selected mutants once, on one forking worker per core (see ``guard.run_all``)."""
    selected = {
        item.callspec.params["mutant"].id
        for item in request.session.items
        if hasattr(item, "callspec") and "mutant" in item.callspec.params
    }
    todo = [m for m in MUTANTS if m.id in selected and not guard.problems([m])]
    return {o.mutant.id: o for o in guard.run_all(todo)}


@pytest.mark.parametrize("mutant", MUTANTS, ids=[m.id for m in MUTANTS])
def test_mutant_is_caught_by_its_module_tests(mutant: guard.Mutant, outcomes: dict[str, guard.Outcome]):
    if mutant.id not in outcomes:
        pytest.fail(f"{mutant.id}: not run, its entry is stale: {guard.problems([mutant])}")
    out = outcomes[mutant.id]
    assert out.returncode != 0, f"mutant {mutant.id} of {mutant.file} survived {', '.join(mutant.tests)}"
    assert out.killed, f"mutant {mutant.id}: pytest exited {out.returncode} (not a test failure):\n{out.output[-1500:]}"
