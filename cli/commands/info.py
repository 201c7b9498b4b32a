"""`gtrl info`: parameter counts and per-sample MACs/FLOPs of a model configuration."""
from __future__ import annotations

import json

from envs.env_config import EnvConfig
from gtrl_common import dataclass_flags
from gtrl_common.errors import GTRLError
from gtrl_jax import encoders
from gtrl_jax.model_config import ModelConfig

NAME = "info"
HELP = ("Parameter counts (encoder, actor, critic) and per-sample MACs / XLA FLOPs of the "
        "networks for a model configuration")


def add_arguments(parser) -> None:
    parser.add_argument("--model", choices=encoders.names(), default="got",
                        help="actor-side encoder (sets ModelConfig.encoder)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    env = EnvConfig()
    parser.add_argument("--image-width", type=int, default=env.image_width, help="image width W")
    parser.add_argument("--image-height", type=int, default=env.image_height, help="image height H")
    parser.add_argument("--channels", type=int, default=env.channels, help="channels per frame (3 RGB, 1 grey)")
    parser.add_argument("--frames", type=int, default=env.frames, help="stacked frames")
    dataclass_flags.add_arguments(parser, ModelConfig, skip=("encoder",))


def run(args) -> int:
    from gtrl_jax import complexity

    if min(args.image_width, args.image_height, args.channels, args.frames) < 1:
        raise GTRLError("--image-width, --image-height, --channels and --frames must be >= 1")
    cfg = ModelConfig(encoder=args.model, **dataclass_flags.overrides(args, ModelConfig))
    image_shape = EnvConfig(image_width=args.image_width, image_height=args.image_height,
                            channels=args.channels, frames=args.frames).image_shape
    report = complexity.model_complexity(cfg, image_shape)
    print(json.dumps(report, indent=2) if args.json else complexity.format_report(report))
    return 0
