"""`gtrl export`: a trained actor -> plain numpy weights for the robot runtime.

    gtrl export --run runs/paper --out policy.npz [--seed 2]
    gtrl export --checkpoint runs/paper/checkpoints/49 --out policy.npz
    gtrl export --run runs/paper --out robot/policy.npz --force     # replace an existing file

Writes (atomically) one `.npz`: the actor's encoder + head arrays under '/'-joined names and a
`__meta__` JSON with everything the runtime needs (model, image size, frame stack, goal
normaliser, action mapping, format version, and the source: the run folder's name, the
checkpoint, agent and seed, never an absolute path). An existing --out is never replaced
without --force: it may be the file a robot runs. Load it with
`gtrl_jax.runtime.inference.load` — numpy only. The file also works as `gtrl train --init`.
"""
from __future__ import annotations

import pathlib

from gtrl_common.errors import GTRLError
from cli.commands.eval import checkpoint_source

NAME = "export"
HELP = "Export a trained actor to a numpy .npz that gtrl_jax.runtime.inference loads without jax"


def add_arguments(parser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", help="run folder written by `gtrl train` (its newest checkpoint)")
    src.add_argument("--checkpoint", help="one checkpoint folder, RUN/checkpoints/<chunk>")
    parser.add_argument("--out", required=True, help="output file, e.g. policy.npz")
    parser.add_argument("--force", action="store_true",
                        help="replace --out if it exists (by default an existing file is kept)")
    parser.add_argument("--seed", type=int, default=0,
                        help="which agent of a multi-seed run (index 0..seeds-1)")


def run(args) -> int:
    out = pathlib.Path(args.out)
    if out.suffix != ".npz":
        raise GTRLError(f"--out {out} must end in .npz")
    if out.is_dir():
        raise GTRLError(f"--out {out} is a folder: give the policy file's path, e.g. {out / 'policy.npz'}")
    if out.exists() and not args.force:
        raise GTRLError(f"--out {out} exists (a robot's policy file?): pass --force to replace "
                        f"it, or choose another --out")
    from train.policies import export_agent

    run_dir, chunk = checkpoint_source(args)
    meta = export_agent(run_dir, chunk, args.seed, out)
    print(f"gtrl export: wrote {out} ({meta['model']['encoder']}, "
          f"{meta['image_width']}x{meta['image_height']}x{meta['channels']}x{meta['frames']}, "
          f"from {meta['source']})")
    return 0
