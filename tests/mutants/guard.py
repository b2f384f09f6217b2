"""The mutant guard: apply each curated mutant of ``core.toml`` to a copy of ``src/`` and require its tests to fail.

The real source files are never edited: the package is copied into a temporary folder, one file of the copy is
rewritten per mutant (and restored afterwards), and pytest runs in a subprocess with the copy first on
``PYTHONPATH``. Each mutant runs only the test files listed for it, with ``-x -q -m "not slow"``. Mutants run on
one forking worker per core, each with its own copy (``MUTANT_GUARD_WORKERS=N`` sets how many).

Usage (from the repository root)::

    PYTHONPATH=$PWD/src python -m tests.mutants.guard            # every mutant, a table of the outcomes
    PYTHONPATH=$PWD/src python -m tests.mutants.guard ID [ID...]  # only these

``tests/test_mutants.py`` runs the same checks inside the test suite.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "src" / "metarelabel"
MUTANTS_FILE = Path(__file__).with_name("core.toml")


@dataclass(frozen=True)
class Mutant:
    id: str
    file: str
    """Path under ``src/metarelabel/``."""
    original: str
    replacement: str
    tests: tuple[str, ...]


def load(path: Path = MUTANTS_FILE) -> list[Mutant]:
    data = tomllib.loads(path.read_text())
    groups: dict[str, list[str]] = data.get("defaults", {})
    out = []
    for m in data["mutant"]:
        tests = m["tests"]
        out.append(
            Mutant(
                m["id"],
                m["file"],
                m["original"],
                m["replacement"],
                tuple(groups[tests] if isinstance(tests, str) else tests),
            )
        )
    return out


def problems(mutants: list[Mutant]) -> list[str]:
    """What is wrong with the list itself: unknown files, snippets that do not occur exactly once, ids repeated."""
    out = []
    ids = [m.id for m in mutants]
    out += [f"duplicate id {i}" for i in sorted({i for i in ids if ids.count(i) > 1})]
    for m in mutants:
        src = PACKAGE / m.file
        if not src.is_file():
            out.append(f"{m.id}: no file src/metarelabel/{m.file}")
            continue
        n = src.read_text().count(m.original)
        if n != 1:
            out.append(f"{m.id}: the original snippet occurs {n} times in {m.file} (must be exactly once)")
        if m.original == m.replacement:
            out.append(f"{m.id}: replacement equals the original")
        for t in m.tests:
            if not (ROOT / t).is_file():
                out.append(f"{m.id}: no test file {t}")
            if Path(t).name == "test_mutants.py":
                out.append(f"{m.id}: the guard must not run itself")
    return out


@contextmanager
def source_copy() -> Iterator[Path]:
    """A temporary ``src`` folder holding a copy of the package (caches left out)."""
    with tempfile.TemporaryDirectory(prefix="mutants-") as tmp:
        dst = Path(tmp) / "src"
        shutil.copytree(PACKAGE, dst / "metarelabel", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        yield dst


@contextmanager
def source_copies(n: int) -> Iterator[list[Path]]:
    """``n`` independent copies of the package (see :func:`source_copy`), one per parallel worker."""
    with ExitStack() as stack:
        yield [stack.enter_context(source_copy()) for _ in range(n)]


def _env(src: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(src), str(ROOT)])
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def imported_from(src: Path) -> str:
    """Where a subprocess with the copy on its path imports the package from (a sanity check of the setup)."""
    code = "import metarelabel, sys; sys.stdout.write(metarelabel.__file__)"
    return subprocess.run(
        [sys.executable, "-c", code], env=_env(src), capture_output=True, text=True, check=True
    ).stdout


@dataclass(frozen=True)
class Outcome:
    mutant: Mutant
    returncode: int
    seconds: float
    output: str

    @property
    def killed(self) -> bool:
        """pytest's exit code 1: some test failed. 0 means the mutant survived; anything else is an error."""
        return self.returncode == 1


def run(m: Mutant, src: Path, timeout: float = 300.0) -> Outcome:
    """Apply ``m`` to the copy under ``src``, run its tests, restore the file."""
    target = src / "metarelabel" / m.file
    text = target.read_text()
    assert text.count(m.original) == 1, f"{m.id}: snippet not found once in the copy"
    target.write_text(text.replace(m.original, m.replacement))
    try:
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-m", "not slow", "-p", "no:cacheprovider", *m.tests]
        try:
            p = subprocess.run(cmd, cwd=ROOT, env=_env(src), capture_output=True, text=True, timeout=timeout)
            rc, out = p.returncode, p.stdout + p.stderr
        except subprocess.TimeoutExpired:
            rc, out = -1, f"timed out after {timeout} s"
        return Outcome(m, rc, time.perf_counter() - t0, out)
    finally:
        target.write_text(text)


PRELOAD = ("numpy", "torch", "pytest", "hypothesis", "gymnasium", "mujoco", "matplotlib", "tqdm")
"""Heavy third-party modules the forking runner imports once; ``metarelabel`` itself is never imported there."""


def default_workers() -> int:
    """How many mutants run at once: ``MUTANT_GUARD_WORKERS`` if set, else the cores this process may use."""
    env = os.environ.get("MUTANT_GUARD_WORKERS")
    if env:
        return max(1, int(env))
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def run_parallel(mutants: list[Mutant], srcs: list[Path], timeout: float = 300.0) -> list[Outcome]:
    """Run the mutants on ``len(srcs)`` forking workers at once, one per source copy (a worker rewrites files of its
    own copy only). A worker imports the heavy libraries once, then forks one child per mutant that puts its copy
    first on ``sys.path`` and runs pytest in-process (about 2 s less per mutant than a fresh interpreter). It reads
    mutant ids from its stdin one at a time and is handed the next one when it reports, so a slow mutant does not
    hold the others back. Outcomes come back in the order of ``mutants``."""
    if not hasattr(os, "fork"):
        return [run(m, srcs[0], timeout) for m in mutants]
    import selectors

    by_id = {m.id: m for m in mutants}
    todo = [m.id for m in mutants]
    errs = [tempfile.TemporaryFile(mode="w+") for _ in srcs]  # each worker's stderr, shown if it fails
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "tests.mutants.guard", "--forked-worker", str(src)],
            cwd=ROOT,
            env=_env(src),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            bufsize=1,
        )
        for src, err in list(zip(srcs, errs, strict=True))[: max(1, min(len(srcs), len(todo)))]
    ]
    sel = selectors.DefaultSelector()
    results: dict[str, Outcome] = {}
    tails: list[str] = []

    def hand_out(p: subprocess.Popen) -> None:
        assert p.stdin is not None
        if todo:
            p.stdin.write(todo.pop(0) + "\n")
            p.stdin.flush()
        else:
            p.stdin.close()

    try:
        for p in procs:
            sel.register(p.stdout, selectors.EVENT_READ, p)
            hand_out(p)
        deadline = time.monotonic() + timeout * max(1, len(mutants))
        while sel.get_map() and time.monotonic() < deadline:
            for key, _ in sel.select(timeout=5.0):
                p = key.data
                line = p.stdout.readline()
                if not line:  # the worker ended
                    sel.unregister(p.stdout)
                    continue
                if line.startswith("@@ "):
                    _, mid, rc, secs, log = line.rstrip("\n").split(" ", 4)
                    text = Path(log).read_text() if Path(log).exists() else ""
                    results[mid] = Outcome(by_id[mid], int(rc), float(secs), text)
                    hand_out(p)
                else:
                    tails.append(line)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
        for err in errs:
            err.seek(0)
            tails.append(err.read()[-2000:])
            err.close()
    if len(results) != len(mutants):
        missing = [m.id for m in mutants if m.id not in results]
        raise RuntimeError(f"forked workers failed on {missing}:\n{''.join(tails)[-4000:]}")
    return [results[m.id] for m in mutants]


def _forked_worker(src: Path, timeout: float = 300.0) -> None:
    import importlib
    import signal

    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:
            pass
    assert "metarelabel" not in sys.modules
    by_id = {m.id: m for m in load()}
    logs = Path(tempfile.mkdtemp(prefix="mutant-logs-"))
    for line in sys.stdin:
        mid = line.strip()
        if not mid:
            continue
        m = by_id[mid]
        target = src / "metarelabel" / m.file
        text = target.read_text()
        target.write_text(text.replace(m.original, m.replacement))
        log = logs / f"{mid}.log"
        t0 = time.perf_counter()
        sys.stdout.flush()
        pid = os.fork()
        if pid == 0:  # child: fresh import of the mutated copy, pytest in-process
            fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            os.dup2(fd, 1)
            os.dup2(fd, 2)
            signal.alarm(int(timeout))
            sys.path.insert(0, str(src))
            import pytest

            rc = pytest.main(["-x", "-q", "-m", "not slow", "-p", "no:cacheprovider", *m.tests])
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(int(rc))
        _, status = os.waitpid(pid, 0)
        rc = os.waitstatus_to_exitcode(status)
        target.write_text(text)
        print(f"@@ {mid} {rc} {time.perf_counter() - t0:.2f} {log}", flush=True)


class CopyNotImported(RuntimeError):
    """A package copy is not what a subprocess with its environment imports (so a mutant would not be tested)."""


def run_all(mutants: list[Mutant], timeout: float = 300.0) -> list[Outcome]:
    """Run ``mutants`` on one forking worker per core (at most one per mutant), each on its own package copy that is
    first checked to be what its subprocess imports; raises :class:`CopyNotImported` otherwise."""
    with source_copies(min(default_workers(), max(1, len(mutants)))) as srcs:
        for src in srcs:
            where = imported_from(src)
            if not where.startswith(str(src)):
                raise CopyNotImported(f"the copy {src} is not what gets imported ({where})")
        return run_parallel(mutants, srcs, timeout)


def main(argv: list[str]) -> int:
    if argv[:1] == ["--forked-worker"]:
        _forked_worker(Path(argv[1]))
        return 0
    mutants = load()
    bad = problems(mutants)
    if bad:
        print("\n".join(bad))
        return 2
    if argv:
        mutants = [m for m in mutants if m.id in argv]
    survived = 0
    t_all = time.perf_counter()
    try:
        outcomes = run_all(mutants)
    except CopyNotImported as err:
        print(err)
        return 2
    for o in outcomes:
        m = o.mutant
        status = "killed" if o.killed else ("SURVIVED" if o.returncode == 0 else f"ERROR rc={o.returncode}")
        survived += not o.killed
        print(f"{status:10s} {o.seconds:6.1f}s  {m.id}  ({m.file})", flush=True)
        if not o.killed:
            print(o.output[-2000:])
    print(f"{len(mutants) - survived}/{len(mutants)} killed in {time.perf_counter() - t_all:.0f} s")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
