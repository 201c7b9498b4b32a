"""`gtrl info`: parameter counts and per-sample MACs/FLOPs of a model configuration."""
from __future__ import annotations

import json

from gtrl_jax import configs
from gtrl_jax.model_config import ENCODERS, ModelConfig

NAME = "info"
HELP = ("Parameter counts (encoder, actor, critic) and per-sample MACs / XLA FLOPs of the "
        "networks for a model configuration")


def add_arguments(parser) -> None:
    parser.add_argument("--model", choices=ENCODERS, default="got",
                        help="actor-side encoder (sets ModelConfig.encoder)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    configs.add_arguments(parser, ModelConfig, skip=("encoder",))


def _m(x: float) -> str:
    return f"{x / 1e6:8.3f} M"


def format_report(report: dict) -> str:
    """Human-readable table of `complexity.model_complexity`'s report."""
    cfg, p, c = report["config"], report["params"], report["per_sample"]
    lines = [
        f"model {cfg['encoder']}: image {cfg['image_height']}x{cfg['image_width']} (HxW), "
        f"{cfg['channels']} ch x {cfg['frames']} frames, grid {cfg['grid'][0]}x{cfg['grid'][1]}, "
        f"D={cfg['dim']}, {cfg['blocks']} blocks x {cfg['heads']} heads x {cfg['head_dim']}, "
        f"MLP {cfg['mlp_dim']}, critic layout {cfg['critic_layout']}"
        + (f" ({cfg['critic_encoder']} critic encoder)" if cfg["critic_layout"] == "separate" else ""),
        "",
        f"{'part':<34}{'params':>12}{'MACs':>14}{'XLA FLOPs':>14}",
    ]
    rows = [("encoder (obs -> latent)", p["encoder"], c["encoder"]),
            ("actor (obs -> mean, log_std)", p["actor"], c["actor"]),
            ("  of which actor head", p["actor_head"], None),
            ("critic" + (" heads (latent, a -> q1, q2)" if cfg["critic_layout"] == "shared"
                         else " (obs, a -> q1, q2)"), p["critic"], c["critic"])]
    for name, n, cost in rows:
        macs = _m(cost["macs"]) if cost else ""
        flops = _m(cost["flops"]) if cost else ""
        lines.append(f"{name:<34}{n:>12,}{macs:>14}{flops:>14}")
    lines.append(f"{'all trainable parameters':<34}{p['total']:>12,}")
    lines += ["", "encoder parameters by module:"]
    lines += [f"  {k:<32}{v:>12,}" for k, v in report["encoder_breakdown"].items()]
    lines += ["", "per single-sample forward pass; " + report["convention"]]
    return "\n".join(lines)


def run(args) -> int:
    from gtrl_jax import complexity

    cfg = ModelConfig(encoder=args.model, **configs.overrides(args, ModelConfig))
    report = complexity.model_complexity(cfg)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0
