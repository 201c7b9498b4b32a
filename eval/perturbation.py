"""The paper's attention perturbation study: success of the GoT-SAC policy on further
evaluation seeds when its essential attention (weights > 0.995) is replaced in the forward pass.

    res = perturbation_study(env, cfg.model, cfg.image_shape, params, world, num_seeds=20,
                             episodes=50)
    perturbation_boxplot(res, "perturbation.png")

Paper: "the success rate ... over another twenty random seeds with fifty episodes each,
dynamically replacing the essential attention (weights higher than 0.995) with a moving average
and 10% of the original value". Here: the protocol of eval/protocol.py (deterministic policy,
fixed start/goal pairs per world) on evaluation seeds seed_offset .. seed_offset + num_seeds - 1
(the main evaluation uses 0 .. n-1, so the default offset 20 gives "another twenty"), once per
rule of gtrl_jax/attention_perturbation.py applied to every query row of every block:
"none", "average" (the stateless moving average defined there) and "scale" (factor 0.1).

The unperturbed rollout also measures how often the rule can fire: the fraction of
(frame, block, head, query row) whose largest weight exceeds the threshold, and the largest
weight seen. When no weight ever exceeds it, "average" and "scale" are the unperturbed
policy by construction; the result then says `threshold_never_reached: True` and adds the
relative rule "top1_scale" (each row's largest weight times factor, whatever its value) as a
separate entry. The paper's rule itself is never changed.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.rollout import run_episodes
from eval import protocol
from gtrl_common.errors import GTRLError, check
from gtrl_jax import distributions
from gtrl_jax.attention_perturbation import AttentionPerturbation
from gtrl_jax.networks import make_networks

__all__ = ["perturbation_study", "perturbation_boxplot", "offset_evaluation_keys",
           "perturbation_for", "STUDY_MODES"]

STUDY_MODES = ("none", "average", "scale", "top1_scale")
LABELS = {"none": "normal", "average": "moving average", "scale": "10% value",
          "top1_scale": "top-1 x factor"}


def offset_evaluation_keys(world: str, num_seeds: int, episodes: int,
                           seed_offset: int) -> jax.Array:
    """PRNG keys (num_seeds, episodes, 2) of evaluation seeds seed_offset .. +num_seeds-1.

    Built exactly as protocol.evaluation_keys (which is seed_offset = 0), so seed s here is
    the same start/goal set that protocol would give as its seed s."""
    check(num_seeds >= 1 and episodes >= 1,
          f"need >= 1 evaluation seed and episode, got {num_seeds} x {episodes}")
    check(seed_offset >= 0, f"seed_offset must be >= 0, got {seed_offset}")
    base = jax.random.fold_in(jax.random.PRNGKey(protocol.EVAL_SEED_BASE),
                              protocol.world_tag(world))
    seeds = seed_offset + jnp.arange(num_seeds)
    per_seed = jax.vmap(lambda s: jax.random.fold_in(base, s))(seeds)
    return jax.vmap(lambda k: jax.vmap(lambda e: jax.random.fold_in(k, e))(
        jnp.arange(episodes)))(per_seed)


def perturbation_for(mode: str, threshold: float = 0.995,
                     factor: float = 0.1) -> AttentionPerturbation | None:
    """The study's rule for `mode` (one of STUDY_MODES): all blocks, all query rows."""
    check(mode in STUDY_MODES, f"perturbation study mode must be one of {STUDY_MODES}, "
                               f"got {mode!r}")
    if mode == "none":
        return None
    if mode == "top1_scale":
        return AttentionPerturbation("topk", threshold, factor, k=1)
    return AttentionPerturbation(mode, threshold, factor)


def _attention_stats(attention, threshold: float):
    """Per frame (N,): query rows whose max weight > threshold, and the max weight, over all
    blocks, heads and query rows."""
    row_max = jnp.stack([a.max(axis=-1) for a in attention], axis=1)    # (N, blocks, heads, T)
    above = (row_max > threshold).sum(axis=(1, 2, 3))
    return above, row_max.max(axis=(1, 2, 3))


def _unperturbed_rollout(env, nets, params, keys, max_steps: int, threshold: float):
    """protocol.rollout with the attention statistics of every acting frame recorded."""
    def policy(state, t):
        latent, attention = nets.encode(params, state.obs, return_attention=True)
        mean, _ = nets.actor(params, latent)       # = nets.deterministic_action's ops
        return distributions.deterministic_action(mean), _attention_stats(attention, threshold)

    return run_episodes(env, keys, max_steps, policy,
                        record=lambda state, aux: {"rows_above": aux[0], "max_weight": aux[1]})


def _summary(out: dict, num_seeds: int, episodes: int, dt: float, seed_offset: int) -> dict:
    """protocol.summarise / aggregate of one rollout, per-seed rows named by their real seed."""
    rows = protocol.summarise(out, num_seeds, episodes, dt)
    for row in rows:
        row["seed"] += seed_offset
    return {"per_seed": rows, "summary": protocol.aggregate(rows),
            "unfinished_episodes": int(out["unfinished"].sum())}


def _threshold_stats(out: dict, rows_per_frame: int) -> dict:
    """Fraction of acting (frame, block, head, query row) with max weight > threshold."""
    active = out["active"]                                   # (T, N): the frames acted on
    frames = int(active.sum())
    rows_above = int(out["rows_above"][active].sum())
    return {"frames": frames, "rows": frames * rows_per_frame, "rows_above": rows_above,
            "fraction_above": rows_above / max(frames * rows_per_frame, 1),
            "max_weight": float(out["max_weight"][active].max()) if frames else float("nan")}


def _run(fn, jit_options, *args) -> dict:
    out = jax.jit(fn, **(jit_options or {}))(*args)
    return jax.tree_util.tree_map(np.asarray, out)


def perturbation_study(env, model_cfg, image_shape, params, world: str, num_seeds: int,
                       episodes: int, modes=("none", "average", "scale"),
                       threshold: float = 0.995, factor: float = 0.1, seed_offset: int = 20,
                       jit_options: dict | None = None) -> dict:
    """Evaluate one agent (`params`, of make_networks(model_cfg, image_shape)) with each
    perturbation mode on evaluation seeds seed_offset.. of `world`. JSON-ready dict:

    modes: {mode: {perturbation (the rule's fields, None for "none"), per_seed, summary,
        unfinished_episodes, same_outcomes_as_none}}; "none" is always run (first).
    attention: on the unperturbed rollout, {frames, rows, rows_above, fraction_above,
        max_weight}, rows = frames x blocks x heads x T query rows.
    threshold_never_reached: no weight exceeded the threshold, so the threshold rules equal
        "none" by construction; "top1_scale" is then added to modes (if not asked already).
    """
    check(model_cfg.encoder in ("got", "vit"),
          f"the perturbation study needs a transformer encoder ('got' or 'vit'), got "
          f"{model_cfg.encoder!r}")
    modes = ["none"] + [m for m in dict.fromkeys(modes) if m != "none"]
    rules = {m: perturbation_for(m, threshold, factor) for m in modes}   # validates the modes
    max_steps, dt = env.config.max_steps, env.config.dt
    keys = offset_evaluation_keys(world, num_seeds, episodes, seed_offset).reshape(-1, 2)

    base = make_networks(model_cfg, image_shape)
    out = _run(lambda p, k: _unperturbed_rollout(env, base, p, k, max_steps, threshold),
               jit_options, params, keys)
    rows_per_frame = model_cfg.blocks * model_cfg.heads * model_cfg.tokens(model_cfg.encoder)
    stats = _threshold_stats(out, rows_per_frame)
    never = stats["rows_above"] == 0
    if never and "top1_scale" not in modes:
        modes.append("top1_scale")
        rules["top1_scale"] = perturbation_for("top1_scale", threshold, factor)

    results = {"none": {"perturbation": None, **_summary(out, num_seeds, episodes, dt, seed_offset),
                        "same_outcomes_as_none": True}}
    for mode in modes[1:]:
        nets = make_networks(model_cfg, image_shape, attention_perturbation=rules[mode])
        pout = _run(lambda p, k, nets=nets: protocol.rollout(env, nets, p, k, max_steps),
                    jit_options, params, keys)
        results[mode] = {"perturbation": dataclasses.asdict(rules[mode]),
                         **_summary(pout, num_seeds, episodes, dt, seed_offset),
                         "same_outcomes_as_none": bool(np.array_equal(pout["outcome"],
                                                                      out["outcome"]))}
    return {"world": world, "num_seeds": num_seeds, "episodes_per_seed": episodes,
            "seed_offset": seed_offset, "seeds": list(range(seed_offset, seed_offset + num_seeds)),
            "threshold": threshold, "factor": factor, "modes": results, "attention": stats,
            "threshold_never_reached": bool(never)}


def perturbation_boxplot(results: dict, path) -> Path:
    """PNG boxplot of per-seed success rate, normal vs each perturbation mode (the paper's
    figure: median line, star = mean); atomic write. Returns path."""
    from eval.figures import boxplot

    modes = list(results.get("modes", {}))
    if not modes:
        raise GTRLError("perturbation_boxplot needs perturbation_study results with 'modes'")
    groups = {LABELS.get(m, m): [row["success"] for row in results["modes"][m]["per_seed"]]
              for m in modes}
    title = (f"{results.get('num_seeds', '?')} seeds x {results.get('episodes_per_seed', '?')} "
             f"episodes, threshold {results.get('threshold', '?')}")
    if results.get("threshold_never_reached"):
        title += "\n(no weight exceeded the threshold)"
    return boxplot(groups, path, "success rate per evaluation seed", title)
