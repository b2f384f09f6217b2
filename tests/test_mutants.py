"""The mutant guard in the suite: every curated mutant of the numeric core (``tests/mutants/core.toml``) must make
the fast tests of its module fail. See ``tests/mutants/guard.py`` and ``docs/testing.md``."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.mutants import guard

MUTANTS = guard.load()


def test_the_mutant_list_is_current():
    """Every original snippet occurs exactly once in its file (a refactor that moves a line must update the list),
    the test files exist, and there are at least the 30 mutants the guard promises."""
    assert guard.problems(MUTANTS) == []
    assert len(MUTANTS) >= 30


@pytest.fixture(scope="module")
def source_copy() -> Iterator[Path]:
    with guard.source_copy() as src:
        assert guard.imported_from(src).startswith(str(src)), "the copy must be what the subprocess imports"
        yield src


@pytest.mark.parametrize("mutant", MUTANTS, ids=[m.id for m in MUTANTS])
def test_mutant_is_caught_by_its_module_tests(mutant: guard.Mutant, source_copy: Path):
    if guard.PACKAGE.joinpath(mutant.file).read_text().count(mutant.original) != 1:
        pytest.fail(f"{mutant.id}: snippet is stale (see test_the_mutant_list_is_current)")
    out = guard.run(mutant, source_copy)
    assert out.returncode != 0, f"mutant {mutant.id} of {mutant.file} survived {', '.join(mutant.tests)}"
    assert out.killed, f"mutant {mutant.id}: pytest exited {out.returncode} (not a test failure):\n{out.output[-1500:]}"
