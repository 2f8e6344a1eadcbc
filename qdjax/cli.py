"""Command line: `qdjax list`, `qdjax show ALGO`,
`qdjax run ALGO ENV --budget N --seeds S --out DIR [--set KEY=VALUE ...]` and
`qdjax experiment SPEC --out DIR` (algorithms x environments, on one process or many: see
`qdjax.spec` and `qdjax.experiment`).

`--set` reaches every setting of an algorithm's parts (`--set selection.warmup=10`), swaps a
part for another kind (`--set scheduler=ucb`), or sets the environment's parameters with an
`env.` prefix (`--set env.episode_length=500`); everything is checked before anything is
written or compiled. `--devices N` spreads the seeds over the first N local devices (default:
all of them; see `qdjax.runner`).
"""
from __future__ import annotations

import argparse
import os
import sys

import envs
from qdjax import algorithms, runner
from qdjax import config as config_lib


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors as one `qdjax: error: ...` line (exit code 2)."""

    def error(self, message: str):
        command = self.prog.split()[1:]  # `qdjax run` -> ['run']
        self.exit(2, f"qdjax: error: {message} (see qdjax {command[0] + ' ' if command else ''}--help)\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="qdjax", description="Quality-diversity search for sparse rewards, in JAX.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("list", help="list algorithms and environments")
    show = sub.add_parser("show", help="print an algorithm's composition and every setting with its default")
    show.add_argument("algo", help="algorithm name (see `qdjax list`)")
    r = sub.add_parser("run", help="run an algorithm on an environment for several seeds")
    r.add_argument("algo", help="algorithm name (see `qdjax list`)")
    r.add_argument("env", help="environment name (see `qdjax list`)")
    r.add_argument("--budget", type=int, required=True, help="evaluations per seed")
    r.add_argument("--seeds", type=int, default=1, help="number of seeds, run together in one call (default 1)")
    r.add_argument("--first-seed", type=int, default=0, help="seeds are first-seed .. first-seed+seeds-1")
    r.add_argument("--out", required=True, help="run folder (must be empty unless --overwrite or --resume)")
    r.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting of the algorithm, or of the environment with env.KEY")
    r.add_argument("--overwrite", action="store_true", help="replace the results in a non-empty --out")
    r.add_argument("--resume", action="store_true", help="continue from --out's checkpoint")
    _run_options(r)
    x = sub.add_parser(
        "experiment", help="run algorithms x environments (cells), on one process or many hosts",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run every algorithm of SPEC on every environment: each cell is an ordinary run folder\n"
                    "OUT/<algo>__<env>[__tag]/, written as `qdjax run` writes it; then OUT/report.json, report.md,\n"
                    "report.png.\n\n" + spec_format() + "\n\n"
                    "Several processes (jax.distributed: --coordinator, --num-processes and --process-id; or\n"
                    "--distributed; or detected, when srun / mpirun started several tasks): cell i runs on process\n"
                    "i % N, with the seeds sharded over that process's local devices; each process writes only its\n"
                    "cells' folders, and process 0 writes the report once every cell is done (README: Many hosts).")
    x.add_argument("spec", nargs="?", help="the spec file (TOML, or JSON for a .json file), or thesis:<chapter> "
                   "for a chapter of the thesis (--list names them)")
    x.add_argument("--list", action="store_true", help="list the thesis's chapters shipped as specs, and exit")
    x.add_argument("--out", help="experiment folder: one run folder per cell, and the report")
    x.add_argument("--seeds", type=int, default=None, help="seeds per cell instead of the spec's (a smaller run)")
    x.add_argument("--budget-scale", type=float, default=1.0, metavar="X",
                   help="multiply every cell's budget by X (e.g. 0.04 for 20,000 of 500,000); the report says so")
    x.add_argument("--only", default=None, metavar="PATTERNS",
                   help="run only the cells whose folder name matches one of these comma-separated shell patterns "
                        "(e.g. 'ns__*,serene__hardmaze')")
    x.add_argument("--overwrite", action="store_true", help="replace the cells' results in non-empty folders")
    x.add_argument("--resume", action="store_true", help="continue each cell from its checkpoint (finished cells "
                   "are kept, unstarted ones start); any process and device count")
    x.add_argument("--distributed", action="store_true",
                   help="initialize jax.distributed from the cluster's environment (SLURM, Open MPI); automatic "
                        "when srun or mpirun started several tasks")
    x.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="process 0's address, with --num-processes and --process-id (explicit launch)")
    x.add_argument("--num-processes", type=int, default=None, metavar="N", help="number of processes")
    x.add_argument("--process-id", type=int, default=None, metavar="I", help="this process's rank, 0 .. N-1")
    x.add_argument("--wait", type=float, default=None, metavar="SECONDS",
                   help="longest wait for the other processes' cells (default a week)")
    _run_options(x)
    rep = sub.add_parser("report", help="rewrite an experiment's report from its folders (report.md, PNGs)")
    rep.add_argument("out", help="the experiment folder (holding report.json or experiment.json and the cells)")
    rep.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    rep.add_argument("--spec", default=None, help="take the claims, published numbers and notes from this spec "
                     "(a newer version of the one that ran: it must give the same cells)")
    return p


def spec_format() -> str:
    from qdjax.spec import FORMAT

    return FORMAT


def _run_options(r: argparse.ArgumentParser) -> None:
    """The options `run` and `experiment` share (an experiment passes them to every cell)."""
    r.add_argument("--devices", type=int, default=None, metavar="N",
                   help="spread the seeds over the first N local devices (default: all of them); the results "
                        "are the same for any N")
    r.add_argument("--chunk", type=int, default=None, help="steps per compiled chunk (default: about 2%% of the run); fewer where a "
                        f"chunk would last over {runner.CHUNK_SECONDS:g} s")
    r.add_argument("--checkpoint-every", type=float, default=60.0, metavar="SECONDS",
                   help="write checkpoint.npz at least this often (default 60); SIGINT / SIGTERM also checkpoint")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    r.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="keep compiled programs in DIR (JAX's persistent cache): a rerun or --resume of the same "
                        "run loads them instead of compiling again (a learned-space run compiles for minutes)")


def _list() -> None:
    print("algorithms:")
    for name in algorithms.names():
        e = algorithms.REGISTRY[name]
        print(f"  {name:<16} {e.thesis_name + ':':<21} {e.summary}")
    for alias, target in algorithms.ALIASES.items():
        print(f"  {alias:<16} {'':<21} alias of {target}")
    print("environments:")
    for name, cls in sorted(envs.ENVIRONMENTS.items()):
        print(f"  {name:<16} {envs.describe(cls)}")


def _show(name: str) -> None:
    entry = algorithms.resolve(name)
    print(f"{entry.name} ({entry.thesis_name}): {entry.summary}")
    for line in config_lib.describe(entry.config, prefix="  "):
        print(line)
    if entry.env_defaults:
        given = ", ".join(f"env.{k}={v}" for k, v in entry.env_defaults)
        print(f"  environment defaults of `qdjax run` (where the environment has them): {given}")


def split_settings(algo: str, env_name: str, items: list[str]):
    """({dotted algorithm setting: text}, {env parameter: value}) from --set items, checked."""
    pairs = config_lib.parse_items(items)
    for key in ("budget", "seeds", "out", "first-seed", "first_seed"):
        if key in pairs:
            raise ValueError(f"--set {key}=...: {key} is not a setting; use --{key.replace('_', '-')}")
    env_items = {k[len("env."):]: v for k, v in pairs.items() if k.startswith("env.")}
    algo_items = {k: v for k, v in pairs.items() if not k.startswith("env.")}
    if env_name not in envs.ENVIRONMENTS:
        raise ValueError(f"unknown environment {env_name!r}; valid: {', '.join(sorted(envs.ENVIRONMENTS))}")
    env_params = config_lib.typed_fields(envs.ENVIRONMENTS[env_name], env_items, prefix="env.")
    algorithms.configure(algo, algo_items, from_text=True)  # names and types, before anything runs
    return algo_items, env_params


def _experiment(args) -> int:
    """`qdjax experiment`: the spec and the launch are checked in plain Python, then
    jax.distributed starts (it must precede JAX's backend), then every cell is checked."""
    from qdjax import experiment, spec
    from qdjax.run import use_compile_cache

    if args.list:
        for name, path in spec.thesis_specs().items():
            raw = spec.read(path)
            print(f"  thesis:{name:<12} {raw.get('title', '')}")
        return 0
    if args.spec is None or args.out is None:
        raise ValueError("qdjax experiment needs SPEC and --out DIR (or --list)")
    plan = spec.load(args.spec, seeds=args.seeds, budget_scale=args.budget_scale, only=args.only)
    if args.chunk is not None and args.chunk < 1:
        raise ValueError(f"--chunk={args.chunk} is invalid: must be >= 1")
    if args.overwrite and args.resume:
        raise ValueError("--overwrite and --resume exclude each other: replace the cells, or continue them")
    if args.wait is not None and not args.wait > 0:
        raise ValueError(f"--wait={args.wait} is invalid: must be > 0 seconds")
    experiment.initialize(args.distributed, args.coordinator, args.num_processes, args.process_id)
    if args.compile_cache:
        use_compile_cache(args.compile_cache)
    try:
        report = experiment.run_experiment(
            plan, args.out, overwrite=args.overwrite, resume=args.resume, devices=args.devices,
            progress=not args.no_progress, plots=not args.no_plots, chunk_steps=args.chunk,
            checkpoint_seconds=args.checkpoint_every, wait_seconds=args.wait or experiment.DEFAULT_WAIT)
    except experiment.ExperimentError as e:
        print(f"qdjax: error: {e}", file=sys.stderr)
        return 1
    if report is None:
        print(f"qdjax: this process's cells are done; process 0 writes the report in {args.out}/")
        return 0
    for r in report["cells"]:
        print(f"{r['cell']}: coverage {r['coverage']['mean']:.2f} ± {r['coverage']['std']:.2f} % "
              f"({len(r['seeds'])} seeds, {r['wall_seconds']:.1f} s, process {r['process_index']})")
    print(f"report in {args.out}/ ({', '.join(report['files'])})")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "list":
        _list()
        return 0

    # Until the run installs its own handling, a signal finds nothing to save: exit at once.
    guard = runner.Interrupts("interrupted before the run started: nothing was written").__enter__()
    guard.compiling = True
    try:
        if args.command == "show":
            _show(args.algo)
            return 0
        if args.command == "experiment":
            return _experiment(args)
        if args.command == "report":
            from qdjax import report as report_lib

            written = report_lib.rewrite(args.out, plots=not args.no_plots, spec_path=args.spec)
            print(f"report in {args.out}/ ({', '.join(written['files'])})")
            return 0
        algorithms.resolve(args.algo)
        settings, env_params = split_settings(args.algo, args.env, args.settings)
        if args.seeds < 1:
            raise ValueError(f"--seeds={args.seeds} is invalid: must be >= 1")
        if args.chunk is not None and args.chunk < 1:
            raise ValueError(f"--chunk={args.chunk} is invalid: must be >= 1")
        if args.overwrite and args.resume:
            raise ValueError("--overwrite and --resume exclude each other: replace the run, or continue it")
        from qdjax.run import run_to_dir, use_compile_cache

        if args.compile_cache:
            use_compile_cache(args.compile_cache)
        summary = run_to_dir(
            args.algo, args.env, args.budget, range(args.first_seed, args.first_seed + args.seeds), args.out,
            settings=settings, env_params=env_params, overwrite=args.overwrite, resume=args.resume,
            progress=not args.no_progress, chunk_steps=args.chunk, plots=not args.no_plots, from_text=True,
            checkpoint_seconds=args.checkpoint_every, devices=args.devices,
        )
    except ValueError as e:
        print(f"qdjax: error: {e}", file=sys.stderr)
        return 2
    except runner.NonFiniteOutcomes as e:
        print(f"qdjax: error: {e}", file=sys.stderr)
        return 1
    except runner.Stopped as e:
        where = f"{args.out}/<cell>/" if args.command == "experiment" else f"{args.out}/"
        if e.abandoned and not e.evaluations:
            print(f"qdjax: {e}; there was no checkpoint yet: start again with --overwrite", file=sys.stderr)
        else:
            print(f"qdjax: {e}; checkpoint {'kept' if e.abandoned else 'saved'} in {where}checkpoint.npz: continue "
                  "with the same command and --resume", file=sys.stderr)
        if e.abandoned:  # the chunk still computes in a worker thread: leave without waiting for it
            sys.stderr.flush()
            sys.stdout.flush()
            os._exit(e.exit_code)
        return e.exit_code
    except OSError as e:  # a full disk, a lost permission, a folder removed under the run: not bad arguments
        print(f"qdjax: error: the run could not write its files ({e}); every file it wrote is whole (they are "
              "written atomically): fix the folder, then continue with --resume", file=sys.stderr)
        return 1
    finally:
        guard.__exit__()
    if summary.get("already_finished"):
        print(f"{args.out} is a finished run ({summary['algo']} on {summary['env']}, {summary['budget']} evaluations per "
              "seed): nothing to resume")
        return 0
    cov = ", ".join(f"{c:.2f}" for c in summary["coverage"])
    print(f"{summary['algo']} on {summary['env']}: coverage {cov} % (seeds {summary['seeds']}); "
          f"{summary['budget']} evaluations x {len(summary['seeds'])} seed(s) in {summary['wall_seconds']:.1f} s "
          f"({summary['evals_per_second']:.0f}/s on {summary['device']}"
          f"{' x ' + str(summary['n_devices']) if summary['n_devices'] > 1 else ''})")
    print(f"results in {args.out}/ ({', '.join(summary['files'])})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
