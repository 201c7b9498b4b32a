"""`gtrl eval`: the paper's evaluation protocol on a trained run or checkpoint.

    gtrl eval --run runs/paper                       # newest checkpoint, the run's world
    gtrl eval --checkpoint runs/paper/checkpoints/49 --world office
    gtrl eval --run runs/demo --eval-seeds 5 --episodes 20 --json out.json
    gtrl eval --run runs/dr --randomize held-out     # wider randomisation than training saw
    gtrl eval --run runs/demo --pedestrians 8        # the same policy among 8 pedestrians

Prints a table per agent (per evaluation seed, then mean ± std; a sweep's agents name their
combination) and writes JSON
(default RUN/eval/<world>_chunk<N>.json).
"""
from __future__ import annotations

import pathlib

from gtrl_common.errors import GTRLError

NAME = "eval"
HELP = ("Evaluate trained agents with the paper's protocol (fixed start/goal sets, "
        "deterministic actions, 20 seeds x 50 episodes)")


def add_arguments(parser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", help="run folder written by `gtrl train` (its newest checkpoint)")
    src.add_argument("--checkpoint", help="one checkpoint folder, RUN/checkpoints/<chunk>")
    parser.add_argument("--world", default=None,
                        help="world to evaluate in (default: the run's training world)")
    parser.add_argument("--eval-seeds", type=int, default=20, help="evaluation seeds")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per evaluation seed")
    parser.add_argument("--agents", default="all",
                        help="comma-separated agent (training seed) indices, or 'all'")
    parser.add_argument("--randomize", default=None, choices=("off", "training", "held-out"),
                        help="domain randomisation of the evaluation env (default: the run's "
                             "own): off, the training ranges or the wider held-out ranges")
    parser.add_argument("--pedestrians", type=int, default=None,
                        help="pedestrians in the evaluation env (default: the run's own)")
    parser.add_argument("--json", default=None, help="where to write the JSON results")


def checkpoint_source(args):
    """(run folder, chunk or None) from --run / --checkpoint (shared with `gtrl export`)."""
    if args.run is not None:
        run_dir, chunk = pathlib.Path(args.run), None
        if not run_dir.is_dir():
            raise GTRLError(f"--run {run_dir} is not a folder")
    else:
        ck = pathlib.Path(args.checkpoint)
        if not ck.is_dir() or ck.parent.name != "checkpoints" or not ck.name.isdigit():
            raise GTRLError(f"--checkpoint {ck} is not a checkpoint folder "
                            f"(expected RUN/checkpoints/<chunk>)")
        run_dir, chunk = ck.parent.parent, int(ck.name)
    return run_dir, chunk


def run(args) -> int:
    if args.eval_seeds < 1 or args.episodes < 1:
        raise GTRLError("--eval-seeds and --episodes must be >= 1")
    from eval.evaluate import evaluate_run

    run_dir, chunk = checkpoint_source(args)
    changes = {}
    if args.randomize is not None:
        from envs.randomization import ranges
        changes.update(ranges(args.randomize))
    if args.pedestrians is not None:
        changes["pedestrians"] = args.pedestrians
    results = evaluate_run(run_dir, chunk, args.world, args.eval_seeds, args.episodes,
                           args.agents, args.json, changes)
    print(results["table"])
    print(f"gtrl eval: wrote {results['json_path']}")
    return 0
