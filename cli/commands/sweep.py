"""`gtrl sweep`: a grid of training runs (worlds x hyper-parameters x seeds) as trials, one
after another here or queued on a Ray cluster; resumable; one results table.

    gtrl sweep --out runs/lr --grid sweep.toml                         # trials one by one here
    gtrl sweep --out runs/lr --preset fast --seeds 4 --worlds lab,office \\
        --sweep sac.actor_lr=1e-3,3e-4 batch_size=128,256 --backend ray --ray-address auto
    gtrl sweep --out runs/lr --resume [--backend ray]                  # finished trials stay

A TOML grid file:

    preset = "smoke"
    seeds = 2                     # agents per trial, vmapped in its one program
    worlds = ["open_room", "lab"]
    [grid]                        # every combination is a trial
    sac.actor_lr = [1e-3, 3e-4]       # a SAC field (its old flat name actor_lr also works)
    seed = [0, 10]                # repeats of a combination (summary.csv pools them)
    [fixed]                       # the same for every trial
    total_steps = 2000
    env.image_width = 16

OUT/ holds sweep.json, trials/<id>/ (each a `gtrl train` run folder + result.json),
results.csv (per trial and agent) and summary.csv (per combination: mean, std, IQM with a 95 %
bootstrap interval). See train/sweep.py.
"""
from __future__ import annotations

NAME = "sweep"
HELP = ("Run a grid of training runs (worlds x hyper-parameters x seeds) one after another, or "
        "as trials queued on a Ray cluster; resumable, one results table")


def add_arguments(parser) -> None:
    import argparse
    # the examples and the grid file's format below the flags, as written
    parser.formatter_class = type("SweepHelp", (argparse.RawDescriptionHelpFormatter,
                                                parser.formatter_class), {})
    parser.epilog = __doc__.split("\n", 2)[2]
    parser.add_argument("--out", required=True, help="sweep folder to create (or to resume)")
    parser.add_argument("--grid", default=None, metavar="FILE.toml",
                        help="the sweep spec: preset, seeds, worlds, [grid] field = [values], "
                             "[fixed] field = value (format below)")
    parser.add_argument("--preset", default=None, help="without --grid: every trial's preset "
                                                       "(default paper)")
    parser.add_argument("--seeds", type=int, default=None,
                        help="without --grid: agents per trial, vmapped (default 1)")
    parser.add_argument("--worlds", default=None, metavar="W1,W2",
                        help="without --grid: worlds, one set of trials each")
    parser.add_argument("--sweep", nargs="+", default=None, metavar="NAME=V1,V2",
                        help="without --grid: grid fields (gtrl train's --sweep syntax, any "
                             "config field: sac.actor_lr=1e-3,3e-4 env.pedestrians=0,8 seed=0,10)")
    parser.add_argument("--set", nargs="+", default=None, metavar="NAME=V",
                        help="without --grid: fields fixed for every trial (total_steps=2000)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the sweep in --out (its sweep.json); finished trials are "
                             "not run again, interrupted ones resume from their checkpoints")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="local: the trials one after another in this process; ray: one Ray "
                             "task per trial, queued on the cluster's CPUs/GPUs (pip install "
                             "'gtrl-jax[cluster]'; OUT on a filesystem all nodes see)")
    parser.add_argument("--ray-address", default=None, metavar="ADDRESS",
                        help="Ray cluster to join ('auto': the one `ray start` runs on this "
                             "node; ray://HOST:10001 for a remote one); default: $RAY_ADDRESS, "
                             "else a new Ray instance on this machine")
    parser.add_argument("--trial-cpus", type=float, default=1.0,
                        help="Ray: CPUs each trial reserves")
    parser.add_argument("--trial-gpus", type=float, default=0.0,
                        help="Ray: GPUs each trial reserves (1 on a GPU cluster: one device per "
                             "trial)")


def spec_from_args(args):
    """The SweepSpec: --grid's file, or the flags; with --resume the folder's own."""
    import json
    import pathlib

    from gtrl_common.errors import GTRLError
    from train import sweep

    flags = [n for n in ("preset", "seeds", "worlds", "sweep", "set")
             if getattr(args, n) is not None]
    if args.grid and flags:
        raise GTRLError(f"--grid gives the whole spec; drop --{flags[0]} (or put it in the file)")
    if args.grid:
        return sweep.load_spec(args.grid)
    if args.resume and not flags:
        saved = pathlib.Path(args.out) / "sweep.json"
        if not saved.is_file():
            raise GTRLError(f"--resume: {args.out} has no sweep.json; is it a `gtrl sweep` folder?")
        return sweep.SweepSpec.from_dict(json.loads(saved.read_text()))
    fixed = {}
    for entry in args.set or ():
        name, eq, value = entry.partition("=")
        if not eq:
            raise GTRLError(f"--set {entry!r}: expected NAME=VALUE")
        fixed[name.strip().replace("-", "_")] = sweep.parse_value(value.strip())
    return sweep.SweepSpec.from_dict({
        "preset": args.preset or "paper", "seeds": args.seeds or 1,
        "worlds": args.worlds.split(",") if args.worlds else [],
        "grid": sweep.parse_grid(args.sweep or ()), "fixed": fixed})


def run(args) -> int:
    import os

    from train import sweep

    spec = spec_from_args(args)
    address = args.ray_address or os.environ.get("RAY_ADDRESS")
    summary = sweep.run_sweep(spec, args.out, resume=args.resume, backend=args.backend,
                              address=address, cpus=args.trial_cpus, gpus=args.trial_gpus)
    print(f"gtrl sweep: {args.out}: results.csv, summary.csv")
    for row in summary:
        print(f"  {row['combination']}: return {row['return_mean']:.1f} ± {row['return_std']:.1f}"
              f" (IQM {row['return_iqm']:.1f}), success {row['success_rate_mean']:.2f} "
              f"({row['agents']} agent(s))")
    return 0
