"""Fuzzing the whole command line: generated argument lists for every subcommand and config key.

Each case calls :func:`metarelabel.cli.main` in-process (cwd: a sandbox) and checks what ``docs/reliability.md``
promises: no traceback; exit 0, 2 (bad input) or 1 only from the NaN guard; an error is one line on stderr
``metarelabel: error: ...``; nothing outside the paths the command names is created or changed. Configs that pass
validation are trained for real when they are tiny (a few per run); bigger valid ones stop right after validation.

Derandomised: ``FUZZ_SEED`` (default 0) and ``FUZZ_CASES`` (default 400) choose the cases; the larger run in
``docs/reliability.md`` is ``FUZZ_CASES=3000 FUZZ_SEED=2 FUZZ_REAL_RUNS=30 pytest -s tests/test_fuzz_cli.py``
(``FUZZ_REPORT=FILE`` writes every finding to FILE).
"""

from __future__ import annotations

import importlib
import json
import os
import random
import shutil
import signal
import string
import time
from collections import Counter
from pathlib import Path

import pytest

from metarelabel import make_config
from metarelabel.algorithms import ALGORITHMS
from metarelabel.cli import main
from metarelabel.config import all_keys
from metarelabel.envs.registry import family_names
from metarelabel.train import train
from tests.test_config_cli import TINY, tiny_config

train_mod = importlib.import_module("metarelabel.train")

CASES = int(os.environ.get("FUZZ_CASES", "400"))
SEED = int(os.environ.get("FUZZ_SEED", "0"))
REAL_RUNS = int(os.environ.get("FUZZ_REAL_RUNS", "4"))
CASE_TIMEOUT = 30
"""Seconds a case may take (a hang is a finding)."""

KEYS = sorted({k for a in ALGORITHMS for k in all_keys(make_config("point-robot-far", algo=a))})
VALUES = [
    *("-1", "0", "1", "2", "3", "0.5", "1.5", "-0.5", "1e-3", "nan", "inf", "-inf", "1e400", "-1e9", "1e12"),
    *("abc", "", " ", "[1, 2]", "{}", '{"a": 1}', "none", "true", "false", "(16,)", "(0,)", "()", "2**70"),
    *("99999999999999999999", "\x00", "é", "dense", "sparse", "cpu", "cuda", "auto", "cuda:0", "point-robot"),
    *("htr-ec", "pearl", "fast", "paper", "final", "future", "rlkit", "bf16", "fp32", "\n", "a=b"),
]
KINDS = ("train", "eval", "plot", "report", "sweep", "bench", "list")
SMALL_FAMILIES = ("point-robot", "point-robot-far", "point-robot-params")


class Stopped(BaseException):
    """Raised in place of training a valid but not tiny config (not an Exception: nothing in the CLI catches it)."""


def tiny_enough(cfg) -> bool:
    c, e, a = cfg.collect, cfg.eval, cfg.agent
    return (
        cfg.env.family in SMALL_FAMILIES
        and cfg.device in ("cpu", "auto")
        and c.num_iterations <= 3
        and c.num_train_steps_per_itr <= 5
        and c.meta_batch * c.batch_size <= 64
        and c.embedding_batch_size <= 16
        and c.num_initial_steps <= 60
        and c.num_steps_prior + c.num_steps_posterior + c.num_extra_rl_steps_posterior <= 90
        and (cfg.env.n_train_tasks or 99) <= 6
        and (cfg.env.n_test_tasks or 99) <= 3
        and e.num_evals * e.num_steps_per_eval <= 150
        and (e.n_train_tasks or 1) <= 4
        and getattr(a, "net_size", 0) <= 32
        and getattr(a, "n_layers", 0) <= 2
        and all(h <= 32 for h in getattr(a, "encoder_hidden", ()))
        and getattr(cfg.relabel, "ec_buffer_size", 0) <= 100_000
        and getattr(cfg.relabel, "ec_max_cells", 0) <= 10_000
    )


# --------------------------------------------------------------------------------------------------- the sandbox


@pytest.fixture(scope="module")
def sandbox(tmp_path_factory) -> Path:
    """Inputs the cases draw from: a finished run, damaged copies, config and spec files of every kind."""
    root = tmp_path_factory.mktemp("fuzz")
    fin = root / "inputs" / "finished"
    train(tiny_config(), run_dir=fin, quiet=True)
    inputs = root / "inputs"
    for name, change in (
        ("flipped", lambda d: _flip(d / "checkpoints" / "last.pt")),
        ("no-ckpt", lambda d: shutil.rmtree(d / "checkpoints")),
        ("bad-config", lambda d: (d / "config.json").write_bytes(b"\xff{")),
        ("other-family", lambda d: _edit_config(d, family="no-such-family")),
        ("short-progress", lambda d: (d / "progress.csv").write_text("Iteration\n")),
    ):
        shutil.copytree(fin, inputs / name, ignore=shutil.ignore_patterns("run.lock"))
        change(inputs / name)
    (inputs / "plain.txt").write_text("not a run\n")
    (inputs / "not-utf8.json").write_bytes(b"\xff\xfe{}")
    (inputs / "deep.json").write_text("[" * 50_000)
    (inputs / "array.json").write_text("[1, 2]")
    (inputs / "valid.json").write_text(json.dumps(json.loads((fin / "config.json").read_text())))
    (inputs / "bad-keys.json").write_text(json.dumps({"agent": {"nope": 1}}))
    (inputs / "spec.toml").write_text('root = "sweep_out"\nseeds = [0, 1]\n[axes]\n"agent.kl_lambda" = [0.1, 1.0]\n')
    (inputs / "bad-spec.toml").write_text("root = [\n")
    (inputs / "spec-keys.json").write_text(json.dumps({"root": "x", "nope": 1}))
    (inputs / "spec-axes.json").write_text(json.dumps({"root": "x", "axes": {"seed": [1]}}))
    (inputs / "spec.yaml").write_text("root: x\n")
    return root


def _flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _edit_config(run: Path, family: str) -> None:
    cfg = json.loads((run / "config.json").read_text())
    cfg["env"]["family"] = family
    (run / "config.json").write_text(json.dumps(cfg))


# --------------------------------------------------------------------------------------------------- generating


def _text(rng: random.Random, n: int = 8) -> str:
    return "".join(rng.choice(string.printable) for _ in range(rng.randint(0, n)))


class Gen:
    """Builds one case: an argument list and the paths it may write (relative to the sandbox)."""

    def __init__(self, rng: random.Random, case: int) -> None:
        self.rng = rng
        self.case = case
        self.writable: list[str] = []

    def pick(self, *options):
        return self.rng.choice(options)

    def out(self, name: str) -> str:
        path = f"out/{self.case}/{name}"
        self.writable.append(f"out/{self.case}")
        return path

    def run_input(self) -> str:
        return self.pick(
            "inputs/finished",
            "inputs/flipped",
            "inputs/no-ckpt",
            "inputs/bad-config",
            "inputs/other-family",
            "inputs/short-progress",
            "inputs/plain.txt",
            "inputs/missing",
            "",
            "/dev/null",
        )

    def number(self) -> str:
        return self.pick("-5", "-1", "0", "1", "2", "3", "1e3", "abc", "", "99999999999999999999", "1.5")

    def overrides(self, n: int) -> list[str]:
        out = []
        for _ in range(n):
            r = self.rng.random()
            if r < 0.75:
                key = self.rng.choice(KEYS)
            elif r < 0.85:
                key = "env.params." + self.pick("goal_radius", "horizon", "nope", "")
            else:
                key = _text(self.rng, 12)
            value = self.rng.choice(VALUES) if self.rng.random() < 0.85 else _text(self.rng)
            out.append(f"{key}={value}" if self.rng.random() < 0.95 else key)
        return out

    def train(self) -> list[str]:
        g = self
        argv = ["train", "--quiet"]
        if g.rng.random() < 0.1:
            run = g.pick("inputs/finished", "inputs/flipped", "inputs/bad-config", "inputs/short-progress", "nope")
            if run.startswith("inputs/"):
                copy = g.out("resumed")
                g.writable.append(copy)
                return ["train", "--quiet", "--resume", f"@copy:{run}:{copy}", *g.overrides(g.rng.randint(0, 1))]
            return ["train", "--resume", run]
        if g.rng.random() < 0.85:
            argv += [f"{k}={v}" for k, v in TINY.items()]
        if g.rng.random() < 0.3:
            argv += ["--family", g.pick(*family_names(), "", "nope", "point_robot")]
        if g.rng.random() < 0.25:
            argv += ["--algo", g.pick(*ALGORITHMS, "ser", "ec", "", "nope")]
        if g.rng.random() < 0.15:
            argv += ["--preset", g.pick("fast", "paper", "", "nope")]
        if g.rng.random() < 0.2:
            argv += ["--seed", g.pick("-1", "0", "1", str(2**63), str(2**64), "x", "1.5")]
        if g.rng.random() < 0.15:
            argv += ["--device", g.pick("cpu", "cuda", "cuda:7", "gpu", "", "auto", "mps")]
        if g.rng.random() < 0.15:
            argv += [
                "--config",
                g.pick(
                    *(f"inputs/{n}" for n in ("not-utf8.json", "deep.json", "array.json")),
                    "inputs/valid.json",
                    "inputs/bad-keys.json",
                    "inputs",
                    "inputs/missing.json",
                ),
            ]
        r = g.rng.random()
        if r < 0.75:
            argv += ["--run-dir", g.out("run")]
        elif r < 0.95:
            argv += ["--run-dir", g.pick("", "/dev/null", "/dev/null/x", "inputs/plain.txt/run", "x" * 300)]
        else:
            g.writable.append("runs")  # the default run directory, runs/<family>/<algo>/<time>_s<seed>
        if g.rng.random() < 0.1:
            argv.append("--overwrite")
        argv += g.overrides(g.rng.choice((0, 1, 1, 2, 3)))
        g.rng.shuffle(argv[2:]) if g.rng.random() < 0.1 else None
        return argv

    def eval(self) -> list[str]:
        g = self
        argv = ["eval", g.run_input()]
        for flag in ("--num-evals", "--steps-per-eval", "--exp-traj", "--seed"):
            if g.rng.random() < 0.3:
                argv += [flag, g.number()]
        if g.rng.random() < 0.2:
            argv += ["--device", g.pick("cpu", "cuda", "gpu", "")]
        if g.rng.random() < 0.15:
            argv.append("--stochastic")
        if g.rng.random() < 0.4:
            argv += ["--json", g.pick(g.out("e.json"), "out/missing-dir/e.json", "inputs", "")]
        return argv

    def plot(self) -> list[str]:
        g = self
        runs = [g.run_input() for _ in range(g.rng.randint(1, 3))]
        argv = ["plot", *runs]
        if g.rng.random() < 0.9:
            argv += ["-o", g.pick(g.out("c.png"), g.out("c.pdf"), g.out("c"), "inputs", "", "out/missing-dir/c.png")]
        if g.rng.random() < 0.3:
            argv += [g.pick("--x", "--y"), g.pick("Iteration", "nope", "", "AverageReturn_all_test_tasks")]
        return argv

    def report(self) -> list[str]:
        g = self
        argv = ["report", *[g.run_input() for _ in range(g.rng.randint(1, 2))]]
        if g.rng.random() < 0.9:
            argv += ["-o", g.pick(g.out("report"), "inputs/plain.txt", "")]
        if g.rng.random() < 0.4:
            argv += ["--group-by", g.pick("seed", "agent.kl_lambda", "nope", "", ",,", "algo,seed")]
        return argv

    def sweep(self) -> list[str]:
        g = self
        spec = g.pick(
            "inputs/spec.toml",
            "inputs/bad-spec.toml",
            "inputs/spec-keys.json",
            "inputs/spec-axes.json",
            "inputs/spec.yaml",
            "inputs/missing.toml",
            "inputs",
            "",
        )
        argv = ["sweep", spec, "--dry-run"]
        if g.rng.random() < 0.3:
            argv += ["--workers", g.number()]
        if g.rng.random() < 0.2:
            argv += ["--backend", g.pick("local", "ray", "nope")]
        if g.rng.random() < 0.1:
            argv += ["--address", g.pick("local", "x")]
        return argv

    def bench(self) -> list[str]:
        g = self
        argv = ["bench", "--no-envs"]
        argv += g.pick(
            ["--steps", g.pick("-1", "0", "x")],
            ["--threads", g.pick("0", "-2", "x")],
            ["--presets", g.pick("nope", "")],
            ["--device", g.pick("cuda", "gpu", "")],
            ["--family", g.pick("nope", "")],
            [g.pick("nope=1", "agent.net_size=-1", "x")],
            ["--compare", g.pick("agent.fused", "nope=1", "agent.net_size=-1", "agent.fused=maybe")],
        )
        return argv

    def junk(self) -> list[str]:
        g = self
        return [g.pick("train", "eval", "plot", "list", "", "--help", "-h", "--version", _text(g.rng))] + [
            g.pick("--nope", "-x", "a=b", "--", _text(g.rng), "--run-dir") for _ in range(g.rng.randint(0, 3))
        ]

    def build(self) -> list[str]:
        kind = self.rng.choices(
            ["train", "eval", "plot", "report", "sweep", "bench", "list", "junk"], [45, 15, 8, 6, 8, 5, 3, 10]
        )[0]
        return ["list"] if kind == "list" else getattr(self, kind)()


# --------------------------------------------------------------------------------------------------- checking


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in filenames + dirnames:
            p = Path(dirpath) / name
            st = p.lstat()
            out[str(p.relative_to(root))] = (st.st_mtime_ns, st.st_size) if name in filenames else (0, 0)
    return out


def _allowed(path: str, writable: list[str]) -> bool:
    return any(path == w or path.startswith(w.rstrip("/") + "/") for w in writable) or path == "out"


def test_fuzzed_command_lines(sandbox, monkeypatch, capsys):
    monkeypatch.chdir(sandbox)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    real_create = train_mod.Trainer.create
    budget = {"real": REAL_RUNS}

    def create(cfg, *a, **k):
        if tiny_enough(cfg) and budget["real"] > 0:
            budget["real"] -= 1
            return real_create(cfg, *a, **k)
        raise Stopped

    monkeypatch.setattr(train_mod.Trainer, "create", create)

    def too_long(signum, frame):
        raise TimeoutError(f"case ran over {CASE_TIMEOUT} s")

    old_alarm = signal.signal(signal.SIGALRM, too_long)
    rng = random.Random(SEED)
    outcomes: Counter[str] = Counter()
    kind_time: Counter[str] = Counter()
    problems: list[str] = []
    t0 = time.perf_counter()
    repo_runs = Path(__file__).resolve().parents[1] / "runs"
    had_runs = repo_runs.exists()
    for case in range(CASES):
        g = Gen(rng, case)
        argv = g.build()
        for i, a in enumerate(argv):  # a run to resume: a fresh copy of an input, so cases stay independent
            if a.startswith("@copy:"):
                _, src, dst = a.split(":")
                shutil.copytree(src, dst, ignore=shutil.ignore_patterns("run.lock"))
                argv[i] = dst
        before = _snapshot(sandbox)
        t_case = time.perf_counter()
        signal.alarm(CASE_TIMEOUT)
        try:
            code = main(argv)
        except Stopped:
            code = "validated"
        except BaseException as e:  # noqa: BLE001 - any escape from main is a finding
            code = f"raised {type(e).__name__}: {e}"
        finally:
            signal.alarm(0)
        kind_time[argv[0] if argv and argv[0] in KINDS else "junk"] += time.perf_counter() - t_case
        out, err = capsys.readouterr()
        after = _snapshot(sandbox)
        touched = sorted(p for p in set(before) ^ set(after) | {p for p in before if before[p] != after.get(p)})
        stray = [p for p in touched if not _allowed(p, g.writable)]
        outcomes[str(code) if not str(code).startswith("raised") else "raised"] += 1
        why = None
        if isinstance(code, str) and code.startswith("raised"):
            why = code
        elif "Traceback" in out + err:
            why = "traceback printed"
        elif code not in (0, 1, 2, "validated"):
            why = f"exit {code}"
        elif code == 1 and "non-finite" not in err:
            why = "exit 1 without the NaN guard's message"
        elif code in (1, 2) and (len(err.strip().splitlines()) != 1 or not err.startswith("metarelabel: error:")):
            why = f"error not one line: {err!r}"
        elif stray:
            why = f"touched files outside its paths: {stray[:3]}"
        if why:
            problems.append(f"case {case} {argv!r}: {why}")
    signal.signal(signal.SIGALRM, old_alarm)
    seconds = time.perf_counter() - t0
    print(f"\n{CASES} cases (seed {SEED}) in {seconds:.1f} s: {dict(outcomes)}; {len(problems)} problems")
    print("seconds per command: " + ", ".join(f"{k} {v:.1f}" for k, v in kind_time.most_common()))
    if os.environ.get("FUZZ_REPORT"):
        Path(os.environ["FUZZ_REPORT"]).write_text("\n".join(problems) + "\n")
    assert repo_runs.exists() == had_runs, "a case wrote runs/ into the repository"
    assert not problems, "\n".join(problems[:20])
    assert outcomes["2"] > CASES // 3 and outcomes["0"] + outcomes["validated"] > CASES // 20, outcomes
