"""``metarelabel`` command line: a thin layer over the Python API.

Every command that fails on bad input prints one line ``metarelabel: error: ...`` and exits with status 2. A fault of
the environment (a full disk, a read-only directory, memory exhausted) is one line too, with status 3; a stopped
run (SIGINT, SIGTERM) exits with 128 + the signal, and the NaN guard with 1 (``docs/reliability.md``).

Output paths (``eval --json``, ``plot -o``, ``report -o``) are checked before any work: a path that cannot mean a
file (or, for ``report``, a directory) is status 2, a place where no file can be created (read-only, no permission)
status 3; the files are then written atomically, so a write that still fails (a full disk) leaves none half-written.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import NoReturn

from metarelabel.config.overrides import parse_override_args
from metarelabel.config.presets import (
    PRESETS,
    apply_overrides,
    from_dict,
    help_rows_by_algorithm,
    make_config,
    owned_doc,
)
from metarelabel.config.schema import ConfigError, RunConfig


def _one_line(msg: str) -> str:
    """Escape control characters (a value may hold a newline) so that the error stays on one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in msg)


def _fail(msg: str, status: int = 2) -> int:
    print(f"metarelabel: error: {_one_line(msg)}", file=sys.stderr)
    return status


MAIN_JOB: tuple[str, str, dict[str, str]] = ("point-robot-far", "htr-ec", {"relabel.k": "0.3"})
"""What ``metarelabel train`` runs when neither --family nor --algo is given: HTR with Episode Clustering at K = 0.3
on the far-goal sparse point robot (the best method and K of docs/results/htr-point-robot.md)."""


def _build_config(args: argparse.Namespace) -> RunConfig:
    """The config the command line describes (validated later, once, by ``train``)."""
    if args.config is not None:
        path = Path(args.config)
        if not path.is_file():
            raise ConfigError(f"--config {path}: no such file")
        try:
            data = json.loads(path.read_bytes().decode("utf-8"))
        except UnicodeDecodeError as e:
            raise ConfigError(f"--config {path}: not UTF-8 text ({e.reason} at byte {e.start})") from e
        except (json.JSONDecodeError, RecursionError) as e:
            raise ConfigError(f"--config {path}: not valid JSON ({type(e).__name__}: {e})") from e
        except OSError as e:
            raise ConfigError(f"--config {path}: cannot be read ({e.strerror or e})") from e
        try:
            cfg = from_dict(data)
        except RecursionError as e:
            raise ConfigError(f"--config {path}: nested too deeply") from e
    else:
        if args.family is None and args.algo is None:  # the main job
            family, algo, main_overrides = MAIN_JOB
            cfg = apply_overrides(make_config(family, preset=args.preset, algo=algo), main_overrides)
        else:
            family = "point-robot" if args.family is None else args.family
            cfg = make_config(family, preset=args.preset, algo="pearl" if args.algo is None else args.algo)
    overrides = parse_override_args(args.overrides)
    if args.seed is not None:
        overrides["seed"] = str(args.seed)
    if args.device is not None:
        overrides["device"] = args.device
    return apply_overrides(cfg, overrides)


MAX_SEEDS = 256


def parse_seeds(spec: str) -> list[int]:
    """``--seeds``: ``0-4`` (inclusive), ``0,3,7``, or a mix (``0-2,9``); ConfigError for anything else."""
    seeds: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        lo, dash, hi = part.partition("-")
        try:
            rng = range(int(lo), int(hi) + 1) if dash else range(int(part), int(part) + 1)
        except ValueError:
            raise ConfigError(f"--seeds {spec!r}: {part!r} is not a seed or a range a-b (e.g. 0-4 or 0,3,7)") from None
        if not rng:
            raise ConfigError(f"--seeds {spec!r}: empty range {part!r} (write low-high)")
        if rng.start < 0 or rng.stop - 1 > 2**63 - 1:
            raise ConfigError(f"--seeds {spec!r}: seeds must be in [0, 2**63 - 1]")
        if len(rng) + len(seeds) > MAX_SEEDS:
            raise ConfigError(f"--seeds {spec!r}: more than {MAX_SEEDS} seeds in one process")
        seeds.extend(rng)
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds {spec!r}: a seed is given twice")
    return seeds


def _help_config(args: argparse.Namespace) -> int:
    """``train --help-config``: every key, its type, its value in the config this command line builds (the main
    job's without --family/--algo/--config), and its meaning."""
    from dataclasses import asdict

    from metarelabel.algorithms import get_algorithm
    from metarelabel.config import flatten_dict

    try:
        cfg = _build_config(args)
    except ConfigError as e:
        return _fail(str(e))
    values = flatten_dict(asdict(cfg))
    algo = get_algorithm(cfg.algo).name
    print(
        f"# value: the {cfg.algo} config on {cfg.env.family}, preset {cfg.preset} (other --family, --preset, --algo or"
        " key=value arguments show theirs); '-' marks a key of another algorithm"
    )
    print(f"{'key':<42} {'type':<22} {'value':<24} meaning")
    for key, tp, doc, algos in help_rows_by_algorithm():
        mine = key in values and (algos is None or algo in algos)  # a row of the chosen algorithm's setting
        value = _short(repr(values[key])) if mine else "-"
        print(f"{key:<42} {tp:<22} {value:<24} {owned_doc(doc, algos)}")
    return 0


def _short(text: str, width: int = 24) -> str:
    return text if len(text) <= width else text[: width - 3] + "..."


def cmd_train(args: argparse.Namespace) -> int:
    if args.help_config:
        return _help_config(args)
    from metarelabel.config.validate import validate
    from metarelabel.train import (
        CheckpointError,
        EnvironmentFault,
        NonFiniteError,
        TrainingInterrupted,
        default_run_dir,
        train,
        train_seeds,
    )

    try:
        if args.resume:
            # `--resume RUN key=value`: argparse gives the override to --resume; refuse it as an override
            stray = [r for r in args.resume if "=" in r and not Path(r).exists()]
            args.overrides = [*args.overrides, *stray]
            args.resume = [r for r in args.resume if r not in stray]
            given = (args.overrides, args.config, args.run_dir, args.seed, args.seeds, args.device, args.family)
            if any(v is not None and v != [] for v in (*given, args.algo)) or args.overwrite:
                raise ConfigError(
                    "--resume RUN takes no config, overrides, --seed, --seeds, --device, --family, --algo, --run-dir "
                    "or --overwrite"
                )
            if len(args.resume) == 1:
                train(None, run_dir=args.resume[0], resume=True, quiet=args.quiet)
            else:  # several runs of one config: resumed together, their gradient steps batched where possible
                train_seeds(None, args.resume, resume=True, quiet=args.quiet, batched=not args.sequential)
            return 0
        if args.seeds is not None and args.seed is not None:
            raise ConfigError("give --seed or --seeds, not both")
        cfg = _build_config(args)
        if args.progress is False:
            cfg = apply_overrides(cfg, {"progress_bar": "false"})
        if args.seeds is None:
            train(cfg, run_dir=args.run_dir, overwrite=args.overwrite, quiet=args.quiet)
            return 0
        seeds = parse_seeds(args.seeds)
        cfgs = [validate(apply_overrides(cfg, {"seed": str(seed)})) for seed in seeds]
        if args.run_dir is not None:
            dirs = [Path(args.run_dir) / f"s{seed}" for seed in seeds]
        else:
            root = default_run_dir(cfgs[0]).parent
            stamp = time.strftime("%Y%m%d-%H%M%S")
            dirs = [root / f"{stamp}_s{seed}" for seed in seeds]
        train_seeds(cfgs, dirs, overwrite=args.overwrite, quiet=args.quiet, batched=not args.sequential)
    except (ConfigError, FileExistsError, CheckpointError) as e:
        return _fail(str(e))
    except TrainingInterrupted as e:
        print(f"metarelabel: {e}", file=sys.stderr)
        return 128 + e.signum
    except NonFiniteError as e:
        print(f"metarelabel: error: {_one_line(str(e))}", file=sys.stderr)
        return 1
    except EnvironmentFault as e:
        print(f"metarelabel: error: {_one_line(str(e))}", file=sys.stderr)
        return 3
    return 0


def _output_path(flag: str, value: str) -> Path:
    """``value`` as a Path, or ConfigError when no file system could take it (empty, a NUL, a component too long)."""
    path = Path(value)
    if not value.strip() or "\0" in value or any(len(os.fsencode(part)) > 255 for part in path.parts):
        raise ConfigError(f"{flag} {value[:80]!r}: not a usable path (empty, a NUL byte or a component too long)")
    return path


def _check_writable(flag: str, value: str, directory: Path, name: str) -> None:
    """Create and remove at once a temporary file in ``directory`` named as the atomic write of ``name`` will name
    its own (:mod:`metarelabel.io`): what fails here would fail that write.

    Raises:
        EnvironmentFault: no file can be created there (a read-only file system, a permission, no inode left);
            exit status 3.
    """
    from metarelabel.rundir import EnvironmentFault

    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=directory)
    except OSError as e:
        why = e.strerror or str(e)
        raise EnvironmentFault(f"{flag} {value}: cannot write into {directory} ({why}); nothing was run") from e
    os.close(fd)
    os.unlink(tmp)


def _output_file(flag: str, value: str, suffixes: tuple[str, ...] = ()) -> Path:
    """An output file that can be written, checked before any work: not a directory and not a device, with one of
    ``suffixes`` (when given), in an existing directory (else ConfigError, exit 2) where a file can be created (else
    EnvironmentFault, exit 3)."""
    from metarelabel.rundir import EnvironmentFault

    path = _output_path(flag, value)
    try:
        if path.is_dir():
            raise ConfigError(f"{flag} {value!r}: must name a file, not a directory")
        if path.exists() and not path.is_file():
            raise ConfigError(f"{flag} {value}: not a regular file (a device, a pipe); name a file to write")
        if suffixes and path.suffix.lower() not in suffixes:
            raise ConfigError(f"{flag} {path}: name the image with one of {', '.join(suffixes)}")
        if not path.parent.is_dir():
            raise ConfigError(f"{flag} {value}: directory {path.parent} does not exist")
    except OSError as e:  # a directory on the way that this user may not search
        raise EnvironmentFault(f"{flag} {value}: cannot be checked ({e.strerror or e}); nothing was run") from e
    _check_writable(flag, value, path.parent, path.name)
    return path


def _output_dir(flag: str, value: str, names: list[str]) -> Path:
    """An output directory (created later, when the work is done) into which ``names`` can be written, checked
    before any work: a directory or a path whose nearest existing ancestor is one, with no ``names`` entry that is
    not a regular file (else ConfigError, exit 2), where a file can be created (else EnvironmentFault, exit 3)."""
    from metarelabel.rundir import EnvironmentFault

    try:
        path = _output_path(flag, value)
    except ConfigError:
        raise ConfigError(f"{flag} {value[:80]!r}: must name a directory (created if missing)") from None
    try:
        if path.exists():
            if not path.is_dir():
                raise ConfigError(f"{flag} {value!r}: must name a directory (created if missing)")
            for name in names:
                if (path / name).exists() and not (path / name).is_file():
                    raise ConfigError(f"{flag} {value}: {path / name} is in the way (not a regular file)")
            where, probe = path, names[0]
        else:
            where = next(a for a in path.absolute().parents if a.exists())  # "/" exists
            if not where.is_dir():
                raise ConfigError(f"{flag} {value}: cannot be created, {where} is not a directory")
            probe = path.name
    except OSError as e:  # a directory on the way that this user may not search
        raise EnvironmentFault(f"{flag} {value}: cannot be checked ({e.strerror or e}); nothing was run") from e
    _check_writable(flag, value, where, probe)
    return path


def _write_fault(e: OSError, what: str) -> str:
    """The one line of a write that failed after the work (a full disk): what was not written, nothing half-written."""
    where = f" ({e.filename})" if e.filename else ""
    return f"{e.strerror or e}{where}; {what} (no partial file is left)"


def cmd_eval(args: argparse.Namespace) -> int:
    from metarelabel.api import load_run
    from metarelabel.checkpoint import CheckpointError
    from metarelabel.config.validate import validate
    from metarelabel.evaluate import summarize
    from metarelabel.io import atomic_write_json
    from metarelabel.rundir import EnvironmentFault
    from metarelabel.train import NonFiniteError, eval_json, format_eval_table

    try:
        for name in ("num_evals", "steps_per_eval", "exp_traj"):
            v = getattr(args, name)
            if v is not None and v < (1 if name != "exp_traj" else 0):
                raise ConfigError(
                    f"--{name.replace('_', '-')} must be {'>= 0' if name == 'exp_traj' else '> 0'}, got {v}"
                )
        if not 0 <= args.seed <= 2**63 - 1:
            raise ConfigError(f"--seed must be in [0, 2**63 - 1], got {args.seed}")
        out = _output_file("--json", args.json) if args.json is not None else None
        run = load_run(args.run, device=args.device)
        protocol = run.eval_config(
            num_evals=args.num_evals,
            num_steps_per_eval=args.steps_per_eval,
            num_exp_traj_eval=args.exp_traj,
            deterministic=False if args.stochastic else None,
        )
        validate(replace(run.config, eval=protocol))  # sizes that overflow or cannot fit in memory
    except (ConfigError, CheckpointError) as e:
        return _fail(str(e))
    except EnvironmentFault as e:
        return _fail(str(e), 3)
    try:
        results = run.evaluate(
            num_evals=protocol.num_evals,
            seed=args.seed,
            num_steps_per_eval=protocol.num_steps_per_eval,
            num_exp_traj_eval=protocol.num_exp_traj_eval,
            deterministic=protocol.deterministic,
        )
    except NonFiniteError as e:  # NaN weights or a diverged agent: the NaN guard's line, status 1 as in train
        return _fail(str(e), 1)
    summary = summarize(results)
    print(f"Evaluation of {args.run} ({run.config.reward.eval} return):")
    print(format_eval_table(results))
    if out is not None:
        try:
            atomic_write_json(out, eval_json(results, summary, replace(run.config, eval=protocol)))
        except OSError as e:
            return _fail(_write_fault(e, f"--json {out} not written; the results are printed above"), 3)
    return 0


PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".jpg")


def cmd_plot(args: argparse.Namespace) -> int:
    from metarelabel.experiments.plot import plot_runs
    from metarelabel.rundir import EnvironmentFault

    try:
        out = _output_path("-o", args.output)
        out = _output_file("-o", args.output, PLOT_SUFFIXES)
        plot_runs([Path(r) for r in args.runs], out, x=args.x, y=args.y, title=args.title)
    except ValueError as e:  # ConfigError included
        return _fail(str(e))
    except EnvironmentFault as e:
        return _fail(str(e), 3)
    except OSError as e:
        return _fail(_write_fault(e, f"-o {out} not written"), 3)
    print(f"wrote {out}")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    from metarelabel.algorithms import ALGORITHMS
    from metarelabel.config.overrides import all_keys
    from metarelabel.envs.registry import GYM_ENVS, family_names

    print("task families:")
    for name in family_names():
        presets = ", ".join(PRESETS.get(name, {})) or "-"
        print(f"  {name:<28} presets: {presets}")
    print("algorithms (--algo):")
    for a in ALGORITHMS.values():
        aliases = f" (aliases: {', '.join(a.aliases)})" if a.aliases else ""
        print(f"  {a.name:<28} {a.summary}{aliases}")
        settings = ", ".join(all_keys(a.strategy_config(), "relabel.")) or "none"
        needs = ", ".join(sorted(a.requires)) or "nothing beyond the reward"
        print(f"  {'':<28}   agent {a.agent.__name__}, strategy {a.strategy.__name__}; settings: {settings}")
        print(f"  {'':<28}   needs of a family: {needs}")
    print("gymnasium ids:")
    for gid in GYM_ENVS:
        print(f"  {gid}")
    return 0


def _int_list(flag: str, spec: str) -> list[int]:
    try:
        return [int(x) for x in spec.split(",")]
    except ValueError:
        raise ConfigError(f"{flag} {spec!r}: expected comma-separated integers, e.g. 1,2,5,10") from None


def cmd_bench(args: argparse.Namespace) -> int:
    from metarelabel.experiments.bench import run_bench
    from metarelabel.utils import resolve_device

    try:
        for name in ("steps", "threads"):
            if getattr(args, name) < 1:
                raise ConfigError(f"--{name} must be >= 1, got {getattr(args, name)}")
        resolve_device(args.device)
        if args.seed_batch is not None:  # only the seed-batch section (experiments/bench_seeds.py)
            from metarelabel.experiments.bench import machine
            from metarelabel.experiments.bench_seeds import run_seed_bench

            sizes = _int_list("--seed-batch", args.seed_batch)
            family = args.family
            preset = args.presets[0] if len(args.presets) == 1 else "fast"
            out = {
                "machine": machine(),
                "seed_batch": run_seed_bench(
                    sizes,
                    family,
                    preset,
                    steps=args.steps,
                    threads=args.threads,
                    overrides=parse_override_args(args.overrides),
                    device=args.device,
                    batched_overrides=parse_override_args(args.seed_batch_overrides),
                ),
            }
            print(json.dumps(out, indent=2))
            return 0
        out = run_bench(
            presets=args.presets,
            family=args.family,
            steps=args.steps,
            threads=args.threads,
            device=args.device,
            envs=not args.no_envs,
            overrides=parse_override_args(args.overrides),
            compare=[parse_override_args(v.split(",")) for v in args.compare],
        )
    except ConfigError as e:
        return _fail(str(e))
    print(json.dumps(out, indent=2))
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from metarelabel.experiments.sweep import load_spec, plan_sweep, run_sweep

    try:
        spec = load_spec(Path(args.spec))
        if args.dry_run:
            batch = True if args.seed_batch else None
            print(plan_sweep(spec, workers=args.workers, backend=args.backend, seed_batch=batch).format())
            return 0
        summary = run_sweep(
            spec,
            workers=args.workers,
            backend=args.backend,
            address=args.address,
            seed_batch=True if args.seed_batch else None,
        )
    except ConfigError as e:
        return _fail(str(e))
    print(summary.format())
    return summary.exit_code


def cmd_report(args: argparse.Namespace) -> int:
    from metarelabel.experiments.report import ReportError, output_names, write_report
    from metarelabel.rundir import EnvironmentFault

    group_by = [k.strip() for k in args.group_by.split(",") if k.strip()] if args.group_by is not None else None
    try:
        out = _output_dir("-o", args.output, output_names(figures=True, profiles=args.profiles))
        res = write_report([Path(r) for r in args.runs], out, group_by=group_by, profiles=args.profiles)
    except (ReportError, ValueError) as e:  # ValueError: ConfigError, a progress.csv that lacks a plotted column
        return _fail(str(e))
    except EnvironmentFault as e:
        return _fail(str(e), 3)
    except OSError as e:
        return _fail(_write_fault(e, f"the report in {args.output} was not completely written"), 3)
    print(res.markdown.split("\n## Runs")[0].rstrip())
    print("\nwrote " + ", ".join(str(f) for f in res.files))
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with the library's one-line error format (and exit status 2)."""

    def error(self, message: str) -> NoReturn:
        print(f"metarelabel: error: {_one_line(message)} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    from metarelabel._version import __version__

    p = _Parser(prog="metarelabel", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"metarelabel {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser(
        "train", help="meta-train a run (default: HTR-EC, K=0.3, on the far-goal sparse point robot, fast preset)"
    )
    t.add_argument("overrides", nargs="*", help="config overrides key=value, e.g. agent.kl_lambda=0.5")
    t.add_argument(
        "--family",
        default=None,
        help="task family (metarelabel list; default point-robot-far without --algo, else point-robot)",
    )
    t.add_argument(
        "--preset", default="fast", help="preset of the family (default fast; metarelabel list names each family's)"
    )
    t.add_argument("--algo", default=None, help="algorithm (default: htr-ec, K=0.3, without --family; else pearl)")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument(
        "--seeds",
        default=None,
        help="several runs of the config, one per seed (0-4, 0,3,7): one process, one run directory each "
        "(RUN_DIR/s<seed> with --run-dir); PEARL-based algorithms take their gradient steps batched over the runs",
    )
    t.add_argument("--sequential", action="store_true", help="with --seeds: train the runs one after the other")
    t.add_argument("--device", default=None, help="auto, cpu, cuda or cuda:N (the config key device)")
    t.add_argument("--config", help="a config.json to start from (e.g. a previous run's)")
    t.add_argument("--run-dir", help="output directory (default runs/<family>/<algo>/<time>_s<seed>)")
    t.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    t.add_argument(
        "--resume",
        metavar="RUN",
        nargs="+",
        help="continue the run in RUN from its last checkpoint, exactly; several RUNs of one config (--seeds) "
        "are resumed together",
    )
    t.add_argument("--quiet", action="store_true", help="no progress bar and no final table")
    t.add_argument("--no-progress", dest="progress", action="store_false", default=None)
    t.add_argument("--help-config", action="store_true", help="list every config key with its type and meaning")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="re-evaluate a run with the online-adaptation protocol")
    e.add_argument("run")
    e.add_argument("--num-evals", type=int, default=None, help="adaptation runs per task (default: the run's)")
    e.add_argument("--steps-per-eval", type=int, default=None, help="steps per adaptation run (default: the run's)")
    e.add_argument("--exp-traj", type=int, default=None, help="exploration trajectories with prior z (default: run's)")
    e.add_argument("--stochastic", action="store_true", help="sample actions (default: the run's; PEARL: the mean)")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--device", default="cpu")
    e.add_argument("--json", help="also write the results to this JSON file")
    e.set_defaults(func=cmd_eval)

    pl = sub.add_parser("plot", help="learning curves: mean and 95%% bootstrap band over seeds")
    pl.add_argument("runs", nargs="+")
    pl.add_argument("-o", "--output", required=True)
    pl.add_argument("--x", default="Number of env steps total")
    pl.add_argument("--y", default="AverageReturn_all_test_tasks")
    pl.add_argument("--title", default=None)
    pl.set_defaults(func=cmd_plot)

    ls = sub.add_parser("list", help="task families, presets, algorithms")
    ls.set_defaults(func=cmd_list)

    b = sub.add_parser("bench", help="speed and memory benchmark, printed as JSON")
    b.add_argument("--presets", nargs="+", default=["paper", "fast"])
    b.add_argument("--family", default="point-robot")
    b.add_argument("--steps", type=int, default=10, help="timed gradient steps per preset")
    b.add_argument("--threads", type=int, default=1)
    b.add_argument("--device", default="cpu")
    b.add_argument("--no-envs", action="store_true", help="skip the MuJoCo env throughput section")
    b.add_argument(
        "--seed-batch",
        metavar="S,...",
        default=None,
        help="instead: S runs with batched gradient steps against S runs one by one (e.g. 1,2,5,10; the preset "
        "is fast unless one --presets is given)",
    )
    b.add_argument(
        "--seed-batch-overrides",
        nargs="*",
        default=[],
        metavar="K=V",
        help="with --seed-batch: overrides of the batched runs only (e.g. agent.precision=bf16)",
    )
    b.add_argument(
        "--compare",
        action="append",
        default=[],
        metavar="K=V[,K=V]",
        help="a variant to time against the plain config, steps interleaved in one process (repeatable)",
    )
    b.add_argument("overrides", nargs="*", help="config overrides key=value applied to every preset (scaling studies)")
    b.set_defaults(func=cmd_bench)

    sw = sub.add_parser("sweep", help="run a grid of runs from a spec file (docs/sweeps.md); rerun to resume")
    sw.add_argument("spec", help="sweep spec, .toml or .json")
    sw.add_argument("--workers", type=int, default=None, help="parallel runs on the local backend (default: cores)")
    sw.add_argument("--backend", choices=["local", "ray"], default="local")
    sw.add_argument("--address", default=None, help="Ray cluster address, or 'local' to start Ray here")
    sw.add_argument("--dry-run", action="store_true", help="print the points and their run dirs; run nothing")
    sw.add_argument(
        "--seed-batch",
        action="store_true",
        help="train the seeds of each point together in one worker, gradient steps batched (spec key seed_batch)",
    )
    sw.set_defaults(func=cmd_sweep)

    r = sub.add_parser(
        "report", help="table (IQM and mean, 95%% bootstrap CIs, seeds) and learning curves of run groups"
    )
    r.add_argument("runs", nargs="+", help="run directories, or directories containing them (e.g. a sweep root)")
    r.add_argument("-o", "--output", required=True, help="output directory")
    r.add_argument("--group-by", default=None, help="comma-separated config keys groups may differ in")
    r.add_argument("--profiles", action="store_true", help="also draw performance profiles (rliable)")
    r.set_defaults(func=cmd_report)
    return p


OVERRIDE_COMMANDS = ("train", "bench")
"""Commands whose positional ``key=value`` overrides may stand anywhere on the command line."""


def main(argv: list[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        if extra:  # overrides after an option: `a=1 --run-dir X b=2`
            if args.command not in OVERRIDE_COMMANDS or any("=" not in x or x.startswith("-") for x in extra):
                parser.error(f"unrecognized arguments: {' '.join(extra)}")
            args.overrides = [*args.overrides, *extra]
    except SystemExit as e:  # --help (0) or a usage error (2, already reported on one line)
        return int(e.code or 0)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:  # before the run's own handler is installed (start-up) or after it (final plot)
        print("metarelabel: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of stdout went away (`... | head`): stop quietly, as Unix tools do
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush must not fail again
        return 141


if __name__ == "__main__":
    sys.exit(main())
