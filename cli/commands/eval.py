"""`gtrl eval`: the paper's evaluation protocol on a trained run, a checkpoint or a policy file.

    gtrl eval --run runs/paper                       # newest checkpoint, the run's world
    gtrl eval runs/paper                             # the same
    gtrl eval --checkpoint runs/paper/checkpoints/49 --world office
    gtrl eval --run runs/demo --eval-seeds 5 --episodes 20 --json out.json
    gtrl eval --run runs/dr --randomize held-out     # wider randomisation than training saw
    gtrl eval --run runs/demo --pedestrians 8        # the same policy among 8 pedestrians
    gtrl eval policy.npz --preset demo --world lab   # an exported policy file (`gtrl export`)

Prints a table per agent (per evaluation seed, then mean ± std; a sweep's agents name their
combination; "–" where a statistic has no value, e.g. the path length of a seed without a
success) and writes JSON (default RUN/eval/<world>_chunk<N>.json, or POLICY_eval_<world>.json
beside a policy file). A policy file meets the same fixed evaluation set as a run folder; its
env is the --preset's env and world (default: the env defaults and the lab) with the camera
geometry, goal normaliser, action mapping, control period and goal radius of the file's
metadata; --env.FIELD flags change any other env setting.
"""
from __future__ import annotations

import argparse
import pathlib

from gtrl_common import dataclass_flags
from gtrl_common.errors import GTRLError

NAME = "eval"
HELP = ("Evaluate trained agents or an exported policy file with the paper's protocol (fixed "
        "start/goal sets, deterministic actions, 20 seeds x 50 episodes)")
# set by the policy (run or file), or by their own flags
_NOT_ENV_FLAGS = ("image_width", "image_height", "channels", "frames", "pedestrians")


def add_arguments(parser) -> None:
    from envs.env_config import EnvConfig

    parser.add_argument("source", nargs="?", default=None, metavar="POLICY_OR_RUN",
                        help="an exported policy file (.npz, `gtrl export`) or a run folder")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--run", help="run folder written by `gtrl train` (its newest checkpoint)")
    src.add_argument("--checkpoint", help="one checkpoint folder, RUN/checkpoints/<chunk>")
    parser.add_argument("--world", default=None,
                        help="world to evaluate in (default: the run's training world; for a "
                             "policy file the --preset's world, else lab)")
    parser.add_argument("--preset", default=None,
                        help="policy file only: the training preset whose env and world to "
                             "evaluate in (e.g. demo, smoke); the file's metadata fixes the "
                             "camera and action mapping")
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
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                        help="a progress bar over the episodes (on stderr)")
    dataclass_flags.add_arguments(parser, EnvConfig, prefix="env.", skip=_NOT_ENV_FLAGS)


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


def _policy_file(args) -> pathlib.Path | None:
    """The policy file to evaluate, or None for a run folder (args.run set from SOURCE)."""
    given = [name for name, v in (("POLICY_OR_RUN", args.source), ("--run", args.run),
                                  ("--checkpoint", args.checkpoint)) if v is not None]
    if len(given) != 1:
        raise GTRLError("give one of a policy file, a run folder, --run or --checkpoint"
                        + (f" (got {' and '.join(given)})" if given else ""))
    if args.source is None:
        return None
    source = pathlib.Path(args.source)
    if source.is_dir():
        args.run = str(source)
        return None
    if not source.exists():
        raise GTRLError(f"{source} does not exist (expected a policy file .npz or a run folder)")
    return source


def run(args) -> int:
    if args.eval_seeds < 1 or args.episodes < 1:
        raise GTRLError("--eval-seeds and --episodes must be >= 1")
    from envs.env_config import EnvConfig

    policy = _policy_file(args)
    changes = {}
    if args.randomize is not None:
        from envs.randomization import ranges
        changes.update(ranges(args.randomize))
    if args.pedestrians is not None:
        changes["pedestrians"] = args.pedestrians
    changes.update(dataclass_flags.overrides(args, EnvConfig, prefix="env."))
    if policy is not None:
        if args.agents != "all":
            raise GTRLError("--agents picks agents of a run; a policy file holds one")
        from eval.evaluate import evaluate_policy_file
        results = evaluate_policy_file(policy, args.world, args.eval_seeds, args.episodes,
                                       args.json, changes, args.preset, args.progress)
    else:
        if args.preset is not None:
            raise GTRLError("--preset is for a policy file: a run folder evaluates in its own env")
        from eval.evaluate import evaluate_run
        run_dir, chunk = checkpoint_source(args)
        results = evaluate_run(run_dir, chunk, args.world, args.eval_seeds, args.episodes,
                               args.agents, args.json, changes, args.progress)
    print(results["table"])
    print(f"gtrl eval: wrote {results['json_path']}")
    return 0
