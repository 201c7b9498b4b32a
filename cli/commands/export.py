"""`gtrl export`: a trained actor -> plain numpy weights for the robot runtime.

    gtrl export --run runs/paper --out policy.npz [--seed 2]
    gtrl export --checkpoint runs/paper/checkpoints/49 --out policy.npz

Writes (atomically) one `.npz`: the actor's encoder + head arrays under '/'-joined names and a
`__meta__` JSON with everything the runtime needs (model, image size, frame stack, goal
normaliser, action mapping, source checkpoint, format version). Load it with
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
    parser.add_argument("--seed", type=int, default=0,
                        help="which agent of a multi-seed run (index 0..seeds-1)")


def run(args) -> int:
    out = pathlib.Path(args.out)
    if out.suffix != ".npz":
        raise GTRLError(f"--out {out} must end in .npz")
    from train.policies import export_agent

    run_dir, chunk = checkpoint_source(args)
    meta = export_agent(run_dir, chunk, args.seed, out)
    print(f"gtrl export: wrote {out} ({meta['model']['encoder']}, "
          f"{meta['image_width']}x{meta['image_height']}x{meta['channels']}x{meta['frames']}, "
          f"from {meta['source']})")
    return 0
