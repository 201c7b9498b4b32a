"""What a study scale trains, in the numbers the paper's claims depend on: image and patch
geometry, transformer structure, every encoder's parameter count (and their ratio), SAC updates
per agent, seeds, critic layouts, goal distances and the normalised distance they give.

Everything here comes from the configs and `jax.eval_shape` (no parameters are initialised,
nothing is compiled): cheap enough for the tests and for results.json's header.
"""
from __future__ import annotations

import math

import jax

from eval.study.core import ENCODER, METHODS
from gtrl_common import dataclass_flags
from gtrl_jax.complexity import count_params
from gtrl_jax.networks import make_networks

CAPACITY_RATIO = 2.0   # every encoder's parameter count within this factor of every other's


def planned_updates(cfg) -> int:
    """SAC gradient steps per agent that a TrainConfig runs: `updates_per_step` per vector
    step, from the first step whose replay holds `learning_starts` transitions (each vector
    step stores `num_envs`), over num_chunks x chunk_steps env steps."""
    iterations = cfg.num_chunks * cfg.chunk_steps // cfg.num_envs
    first = math.ceil(max(cfg.learning_starts, 1) / cfg.num_envs)     # 1-based
    return max(0, iterations - first + 1) * cfg.updates_per_step


def encoder_counts(model_cfg, image_shape) -> dict:
    """{"got", "vit", "convnet"} (the study's encoders): {"encoder", "actor" (encoder + head)}
    parameter counts of each encoder kind with this ModelConfig's sizes, for images of
    (H, W, C·K)."""
    out = {}
    for kind in dict.fromkeys(ENCODER.values()):
        cfg = dataclass_flags.replace(model_cfg, encoder=kind, critic_layout="shared")
        params = jax.eval_shape(make_networks(cfg, image_shape).init, jax.random.PRNGKey(0))
        out[kind] = {"encoder": count_params(params["encoder"]),
                     "actor": count_params(params["encoder"]) + count_params(params["actor"])}
    return out


def capacity(counts: dict) -> dict:
    """The largest ratio of two encoders' parameter counts and whether it is within
    CAPACITY_RATIO."""
    n = [v["encoder"] for v in counts.values()]
    ratio = max(n) / min(n)
    return {"max_ratio": ratio, "limit": CAPACITY_RATIO, "within_limit": ratio <= CAPACITY_RATIO}


def critic_counts(study) -> dict:
    """{layout: {method: critic parameters (its own encoder, if any, + twin Q heads)}}."""
    out = {}
    for layout in study.layouts:
        out[layout] = {}
        for name in METHODS:
            cfg = study.method_config(name, layout)
            p = jax.eval_shape(make_networks(cfg.model, cfg.image_shape).init,
                               jax.random.PRNGKey(0))
            out[layout][name] = count_params(p["critic"]) + count_params(p.get("critic_encoder", {}))
    return out


def describe(study) -> dict:
    """The scale's design (module docstring) as JSON-ready numbers."""
    cfg = study.base_config()
    e, m = cfg.env, cfg.model
    counts = encoder_counts(m, cfg.image_shape)
    ph, pw = m.patch_size(cfg.image_shape)
    per_method = {}
    for name in METHODS:
        c = study.method_config(name)
        per_method[name] = {"encoder": ENCODER[name], "seeds": c.seeds,
                            "updates_per_agent": planned_updates(c),
                            "env_steps_per_agent": c.num_chunks * c.chunk_steps,
                            "pretrained": name == "gtrl"}
    d_min, d_max = e.goal_min_distance, e.goal_max_distance
    return {
        "image": {"width": e.image_width, "height": e.image_height, "channels": e.channels,
                  "frames": e.frames},
        "transformer": {"grid": list(m.grid), "patch_px": [ph, pw], "tokens": m.tokens("got"),
                        "dim": m.dim, "blocks": m.blocks, "heads": m.heads,
                        "head_dim": m.head_dim, "mlp_dim": m.mlp_dim,
                        "goal_token_position": 0, "vit_readout": m.vit_pool,
                        "vit_position_embedding": m.vit_posemb},
        "convnet": {"channels": list(m.conv_channels), "kernel": m.conv_kernel,
                    "stride": m.conv_stride},
        "params": counts, "capacity": capacity(counts), "critic_params": critic_counts(study),
        "sac": {"batch_size": cfg.batch_size, "num_envs": cfg.num_envs,
                "updates_per_step": cfg.updates_per_step,
                "sampled_per_env_step": cfg.batch_size * cfg.updates_per_step / cfg.num_envs,
                "buffer_size": cfg.buffer_size, "gamma": cfg.sac.gamma,
                "alpha_lr": cfg.sac.alpha_lr, "init_alpha": cfg.sac.init_alpha},
        "methods": per_method, "layouts": list(study.layouts),
        "goals": {"min_m": d_min, "max_m": d_max, "lambda_m": e.lambda_goal,
                  "d_hat_at_start": [min(d_min / e.lambda_goal, 1.0),
                                     min(d_max / e.lambda_goal, 1.0)],
                  "d_hat_at_arrival": min(e.goal_radius / e.lambda_goal, 1.0),
                  "max_steps": e.max_steps},
        "relaxed": list(study.scale.relaxed),
    }
