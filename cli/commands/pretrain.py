"""`gtrl pretrain`: imitation pre-training (DIL) of encoder + actor on expert demonstrations.

    gtrl pretrain --demos demos/ --model got --out pretrain/
    gtrl train --preset paper --out runs/gtrl --init pretrain/policy.npz     # = GTRL
    gtrl pretrain --demos demos/ --model cil --out cil/ --eval-seeds 20 --eval-episodes 50

The image geometry comes from the dataset; the model (--preset NAME's, then --model.* flags)
must match the later `gtrl train` run (its --init check compares them):

    gtrl pretrain --demos demos/ --model got --preset demo --out pre/   # for `gtrl train --preset demo` --eval-episodes > 0 also runs the paper's
evaluation protocol on the pre-trained policy by itself (the BC policy's own success rate;
the only evaluation the MultiModal-CIL baseline gets).
"""
from __future__ import annotations

from gtrl_common import dataclass_flags
from gtrl_jax.model_config import ModelConfig

NAME = "pretrain"
HELP = "Imitation pre-training (DIL) of got/vit/convnet encoder + actor, or the MultiModal-CIL baseline"


def add_arguments(parser) -> None:
    from train.pretrain import PretrainConfig, kinds

    parser.add_argument("--demos", required=True, help="dataset folder written by `gtrl collect`")
    parser.add_argument("--model", default="got", choices=kinds(),
                        help="got / vit / convnet (encoder + actor for `gtrl train --init`) or cil")
    parser.add_argument("--out", required=True, help="output folder to create (must be new or empty)")
    parser.add_argument("--eval-seeds", type=int, default=20, help="evaluation seeds (with --eval-episodes)")
    parser.add_argument("--eval-episodes", type=int, default=0,
                        help="episodes per evaluation seed of the pre-trained policy (0 = skip)")
    parser.add_argument("--world", default=None, help="evaluation world (default: the dataset's)")
    parser.add_argument("--preset", default=None,
                        help="take the model of this training preset (smoke, demo, paper, fast), "
                             "so that `gtrl train --preset NAME --init` fits it; --model.* flags "
                             "layer over it (default: the paper's model)")
    dataclass_flags.add_arguments(parser, PretrainConfig)
    dataclass_flags.add_arguments(parser, ModelConfig, prefix="model.")


def run(args) -> int:
    import dataclasses
    import pathlib

    from eval import protocol
    from eval.evaluate import evaluate_imitation
    from train import demonstrations
    from gtrl_common.errors import GTRLError
    from train import pretrain as pt

    if args.eval_episodes < 0 or args.eval_seeds < 1:
        raise GTRLError("--eval-episodes must be >= 0 and --eval-seeds >= 1")
    demos = demonstrations.load(args.demos)
    cfg = pt.PretrainConfig(**dataclass_flags.overrides(args, pt.PretrainConfig))
    model_kw = dataclass_flags.overrides(args, ModelConfig, prefix="model.")
    if args.preset is not None:
        from train import train_config as tc
        base = dataclasses.asdict(tc.preset(args.preset).model)
        base.pop("encoder")
        model_kw = {**base, **model_kw}
    model_cfg = pt.model_for_demos(demos, args.model, model_kw)
    summary = pt.pretrain(demos, model_cfg, cfg, args.out, kind=args.model)
    print(f"gtrl pretrain: {args.out}: best val RMSE {summary['best_val_rmse']:.4f} at epoch "
          f"{summary['best_epoch']} (untrained {summary['untrained_val_rmse']:.4f}); "
          f"policy {summary['policy']}")
    if args.eval_episodes:
        world = args.world or demos.manifest.get("world")
        res = evaluate_imitation(summary["policy"], world, pt.env_config_of(demos),
                                 args.eval_seeds, args.eval_episodes)
        path = pathlib.Path(args.out) / f"eval_{str(world).replace(':', '_').replace('/', '_')}.json"
        protocol.write_json(path, res)
        print(protocol.format_table([res], [args.model]))
    return 0
