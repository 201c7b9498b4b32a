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

Beside the paper's absolute rule, a relative one (RELATIVE, "readout_top1_scale"): in every
block the readout row's (the goal token's) largest weight times factor, whatever its value, so
the study cuts the strongest attention on the latent's path even where no weight reaches 0.995
(the paper's rule itself is never changed; "top1_scale" does the same on every row).

The unperturbed rollouts also measure how often each rule fires (`firing_stats`): the fraction
of (frame, block, head, query row) whose largest weight exceeds the threshold, over all rows
and over the rows that reach the latent (`latent_rows`), the largest weight seen, and the
readout row's mean largest weight (what the relative rule cuts). When no weight ever exceeds
the threshold, "average" and "scale" are the unperturbed policy by construction and the result
says `threshold_never_reached: True`.

Every agent of a run is evaluated (the same episodes); `success_matrix` gives each rule's
success per (evaluation seed, agent), from which the study (eval/study/stages.py) takes the
paired drop against "none" with its bootstrap CI.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs.rollout import run_episodes
from eval import protocol
from eval.figures import boxplot
from gtrl_common.errors import GTRLError, check
from gtrl_jax import distributions, encoders
from gtrl_jax.attention_perturbation import AttentionPerturbation
from gtrl_jax.networks import make_networks

__all__ = ["perturbation_study", "perturbation_boxplot", "offset_evaluation_keys",
           "perturbation_for", "firing_stats", "latent_rows", "attention_stats", "success_matrix", "STUDY_MODES", "RELATIVE"]

RELATIVE = "readout_top1_scale"     # the relative rule: the readout row's top weight x factor
STUDY_MODES = ("none", "average", "scale", "top1_scale", RELATIVE)
LABELS = {"none": "normal", "average": "moving average", "scale": "10% value",
          "top1_scale": "top-1 x factor", RELATIVE: "readout top-1 x factor"}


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
    """The study's rule for `mode` (one of STUDY_MODES): all blocks; every query row, except
    "readout_top1_scale" (row 0, the readout's, of every block)."""
    check(mode in STUDY_MODES, f"perturbation study mode must be one of {STUDY_MODES}, "
                               f"got {mode!r}")
    if mode == "none":
        return None
    if mode == "top1_scale":
        return AttentionPerturbation("topk", threshold, factor, k=1)
    if mode == RELATIVE:
        return AttentionPerturbation("topk", threshold, factor, k=1, query="readout")
    return AttentionPerturbation(mode, threshold, factor)


def latent_rows(attention):
    """The attention rows that reach the latent (the readout token after the last block): every
    row of the blocks before the last (each token feeds the next block's keys and values) and
    row 0 of the last block (its other rows are never read). From one (..., heads, T, T) array
    per block: [blocks 0..L-2 unchanged, the last block's (..., heads, 1, T)]."""
    return [*attention[:-1], attention[-1][..., :1, :]]


def attention_stats(attention, threshold: float):
    """Per frame (N,): rows (of every block, head and query) whose largest weight exceeds
    `threshold`, the same over the rows that reach the latent (`latent_rows`), the largest
    weight, and the mean over blocks and heads of the readout row's largest weight (what the
    relative rule scales to 10 %)."""
    row_max = jnp.stack([a.max(axis=-1) for a in attention], axis=1)    # (N, blocks, heads, T)
    above = (row_max > threshold).sum(axis=(1, 2, 3))
    latent = sum((a.max(axis=-1) > threshold).sum(axis=(1, 2)) for a in latent_rows(attention))
    return {"rows_above": above, "latent_rows_above": latent,
            "max_weight": row_max.max(axis=(1, 2, 3)),
            "readout_top1": row_max[:, :, :, 0].mean(axis=(1, 2))}


def _unperturbed_rollout(env, nets, params, keys, max_steps: int, threshold: float):
    """protocol.rollout with the attention statistics of every acting frame recorded."""
    def policy(state, t):
        latent, attention = nets.encode(params, state.obs, return_attention=True)
        mean, _ = nets.actor(params, latent)       # = nets.deterministic_action's ops
        return distributions.deterministic_action(mean), attention_stats(attention, threshold)

    return run_episodes(env, keys, max_steps, policy, record=lambda state, aux: aux)


def _summary(out: dict, num_seeds: int, episodes: int, dt: float, seed_offset: int) -> dict:
    """protocol.summarise / aggregate of one rollout, per-seed rows named by their real seed."""
    rows = protocol.summarise(out, num_seeds, episodes, dt)
    for row in rows:
        row["seed"] += seed_offset
    return {"per_seed": rows, "summary": protocol.aggregate(rows),
            "unfinished_episodes": int(out["unfinished"].sum())}


def firing_stats(outs: list[dict], model_cfg) -> dict:
    """How often each rule fires on the unperturbed rollouts `outs` (one per agent), over
    the acting frames: rows, rows_above, fraction_above (every query row of every block and
    head); latent_rows, latent_rows_above, latent_fraction_above (the rows that reach the
    latent, `latent_rows`): the absolute rule's firing rate; max_weight; readout_top1_mean:
    the readout row's mean largest weight, which the relative rule scales to 10 % in every
    frame (it fires on every readout row by construction)."""
    tokens = model_cfg.tokens(model_cfg.encoder)
    per_frame = model_cfg.blocks * model_cfg.heads * tokens
    latent_per_frame = (model_cfg.blocks - 1) * model_cfg.heads * tokens + model_cfg.heads
    frames = sum(int(o["active"].sum()) for o in outs)
    total = lambda key: int(sum(o[key][o["active"]].sum() for o in outs))
    weights = [o["max_weight"][o["active"]] for o in outs if o["active"].any()]
    tops = [o["readout_top1"][o["active"]] for o in outs if o["active"].any()]
    rows, latent = frames * per_frame, frames * latent_per_frame
    return {"frames": frames, "rows": rows, "rows_above": total("rows_above"),
            "fraction_above": total("rows_above") / max(rows, 1),
            "latent_rows": latent, "latent_rows_above": total("latent_rows_above"),
            "latent_fraction_above": total("latent_rows_above") / max(latent, 1),
            "max_weight": float(np.max(np.concatenate(weights))) if weights else float("nan"),
            "readout_top1_mean": float(np.mean(np.concatenate(tops))) if tops else float("nan")}


def _programs(env, model_cfg, image_shape, rules: dict, max_steps: int, threshold: float,
              jit_options) -> dict:
    """One jitted rollout per mode, `params` an argument: every agent (and GTRL beside GoT-SAC,
    the same architecture) reuses the compilation."""
    base = make_networks(model_cfg, image_shape)
    programs = {"none": jax.jit(lambda p, k: _unperturbed_rollout(env, base, p, k, max_steps,
                                                                  threshold),
                                **(jit_options or {}))}
    for mode, rule in rules.items():
        if rule is not None:
            nets = make_networks(model_cfg, image_shape, attention_perturbation=rule)
            programs[mode] = jax.jit(lambda p, k, nets=nets: protocol.rollout(env, nets, p, k,
                                                                              max_steps),
                                     **(jit_options or {}))
    return programs


def success_matrix(result: dict, mode: str) -> np.ndarray:
    """(evaluation seeds, agents) success rates of one mode of a `perturbation_study` result."""
    return np.array([[r["success"] for r in a["per_seed"]]
                     for a in result["modes"][mode]["per_agent"]]).T


def _agent_mean_rows(per_agent: list[dict]) -> list[dict]:
    """Per evaluation seed, the mean over agents of every per-seed statistic (protocol's rows;
    path length and time over the agents with a success)."""
    rows = []
    for s, first in enumerate(per_agent[0]["per_seed"]):
        row = dict(first)
        for k, v in first.items():
            if k not in ("seed", "episodes") and isinstance(v, (int, float)):
                values = np.array([a["per_seed"][s][k] for a in per_agent], np.float64)
                row[k] = float(values[np.isfinite(values)].mean()) if np.isfinite(values).any() \
                    else float("nan")
        rows.append(row)
    return rows


def perturbation_study(env, model_cfg, image_shape, params, world: str, num_seeds: int,
                       episodes: int, modes=("none", "average", "scale", RELATIVE),
                       threshold: float = 0.995, factor: float = 0.1, seed_offset: int = 20,
                       jit_options: dict | None = None, programs: dict | None = None) -> dict:
    """Evaluate the agents `params` (one parameter tree, or a list of them: the agents of one
    run, of make_networks(model_cfg, image_shape)) with each perturbation mode on evaluation
    seeds seed_offset.. of `world`. JSON-ready dict:

    modes: {mode: {perturbation (the rule's fields, None for "none"), per_seed (the mean over
        agents per seed), summary, per_agent [{per_seed, summary, unfinished_episodes}],
        same_outcomes_as_none (every episode of every agent)}}; "none" is always run (first).
        `success_matrix(result, mode)`: its success per (evaluation seed, agent).
    attention: `firing_stats` of the unperturbed rollouts.
    threshold_never_reached: no weight exceeded the threshold, so the threshold rules equal
        "none" by construction (the relative rule, RELATIVE, still cuts the readout's
        strongest weight in every frame).
    `programs`: a dict the caller keeps to share the compiled rollouts between calls on the
    same architecture (filled here on first use).
    """
    check(encoders.get(model_cfg.encoder).attention,
          f"the perturbation study needs an encoder with attention ('got' or 'vit'), got "
          f"{model_cfg.encoder!r}")
    agents = list(params) if isinstance(params, (list, tuple)) else [params]
    check(agents, "perturbation_study needs at least one agent's parameters")
    modes = ["none"] + [m for m in dict.fromkeys(modes) if m != "none"]
    rules = {m: perturbation_for(m, threshold, factor) for m in modes}   # validates the modes
    max_steps, dt = env.config.max_steps, env.config.dt
    keys = offset_evaluation_keys(world, num_seeds, episodes, seed_offset).reshape(-1, 2)
    if programs is None:
        programs = {}
    key = (env.world, env.config, model_cfg, tuple(image_shape), tuple(modes), threshold,
           factor, repr(jit_options))
    if key not in programs:
        programs[key] = _programs(env, model_cfg, image_shape, rules, max_steps, threshold,
                                  jit_options)
    run = programs[key]
    fetch = lambda mode, p: jax.tree_util.tree_map(np.asarray, run[mode](p, keys))

    base = [fetch("none", p) for p in agents]
    firing = firing_stats(base, model_cfg)
    results = {}
    for mode in modes:
        outs = base if mode == "none" else [fetch(mode, p) for p in agents]
        per_agent = [_summary(o, num_seeds, episodes, dt, seed_offset) for o in outs]
        rows = _agent_mean_rows(per_agent)
        results[mode] = {"perturbation": None if rules[mode] is None
                         else dataclasses.asdict(rules[mode]),
                         "per_seed": rows, "summary": protocol.aggregate(rows),
                         "per_agent": per_agent,
                         "same_outcomes_as_none": all(np.array_equal(o["outcome"], b["outcome"])
                                                      for o, b in zip(outs, base))}
    return {"world": world, "num_seeds": num_seeds, "episodes_per_seed": episodes,
            "seed_offset": seed_offset, "seeds": list(range(seed_offset, seed_offset + num_seeds)),
            "agents": len(agents), "threshold": threshold, "factor": factor, "modes": results,
            "attention": firing, "threshold_never_reached": firing["rows_above"] == 0}


def perturbation_boxplot(results: dict, path, label: str = "") -> Path:
    """PNG boxplot of per-seed success rate (the mean over agents), normal vs each perturbation
    mode (the paper's figure: median line, star = mean), `label` (the policy) in the title;
    atomic write. Returns path."""
    modes = list(results.get("modes", {}))
    if not modes:
        raise GTRLError("perturbation_boxplot needs perturbation_study results with 'modes'")
    groups = {LABELS.get(m, m): [row["success"] for row in results["modes"][m]["per_seed"]]
              for m in modes}
    title = (f"{label + ': ' if label else ''}{results.get('agents', 1)} agent(s), "
             f"{results.get('num_seeds', '?')} seeds x {results.get('episodes_per_seed', '?')} "
             f"episodes, threshold {results.get('threshold', '?')}")
    if results.get("threshold_never_reached"):
        title += "\n(no weight exceeded the threshold)"
    return boxplot(groups, path, "success rate per evaluation seed", title)
