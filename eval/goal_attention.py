"""Is the attention goal-guided? The readout attention of a GoT / class-token ViT policy on its
own evaluation episodes, per head and per block, and how far it moves when only the goal changes.

    record = readout_recorder(env, nets, max_steps, jit_options)   # compiled once per model
    episodes = record(params, keys)        # any agent of that architecture (params: an argument)
    metrics = episode_metrics(episodes[0])
    goal_figure(episodes[0], grid, "goal_swap.png")

Per acting frame the policy's readout row (row 0: the goal token / class token as query) of the
last block is recorded per head, and the same frame (image and frame stack unchanged) is
encoded twice more with another goal:
  mirrored: (d_hat, dphi_hat) -> (d_hat, -dphi_hat), the goal reflected left <-> right;
  swapped:  the goal of the next episode in the batch (the first episode takes the last's).
Goal sensitivity = the total-variation distance (eval.attention.tv_distance) between the
readout attention over the patches with the episode's goal and with the other one: 0 = the
goal does not move the attention (a goal-conditional ViT, whose goal joins after the encoder,
is 0 by construction), 1 = the two goals' maps share no patch. The paper's claim (Fig. 6) is
that the GoT's attention follows the goal; it gives no number. Values per frame, averaged over
each episode's frames, then over episodes.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.rollout import run_episodes
from eval import attention as att
from gtrl_jax import distributions, encoders
from gtrl_jax.runtime import frame_stack

__all__ = ["mirrored_goal", "swapped_goal", "readout_recorder", "episode_metrics",
           "agent_metrics", "goal_figure", "attentive"]


def attentive(cfg) -> bool:
    """Whether the encoder has a readout token (GoT, class-token ViT)."""
    return encoders.get(cfg.encoder).readout_token(cfg)


def mirrored_goal(goal, xp=np):
    """(B, goal_dim) goals with dphi_hat (column 1) negated: the goal mirrored left <-> right."""
    return goal * xp.asarray([1.0, -1.0] + [1.0] * (goal.shape[-1] - 2), dtype=goal.dtype)


def swapped_goal(goal, xp=np):
    """(B, goal_dim) goals rolled by one along the batch: each episode gets the next one's."""
    return xp.roll(goal, 1, axis=0)


def readout_recorder(env, nets, max_steps: int, jit_options: dict | None = None):
    """A function (params, keys (N, 2)) -> list of N episode dicts: frames (n, H, W, 3) uint8,
    goal / goal_swapped (n, goal_dim), readout / readout_mirrored / readout_swapped (n, heads, P) (the last
    block's readout row per head, key 0 dropped, not renormalised), readout_blocks
    (n, blocks, heads, P), outcome. One compiled program per (env, networks); N >= 2 for the
    swapped goal."""
    if not attentive(nets.config):
        raise ValueError("goal sensitivity needs a readout token: encoder 'got' or a "
                         "class-token ViT (vit_pool='cls')")
    ch = env.config.channels

    def readout(params, obs):
        latent, attention = nets.encode(params, obs, return_attention=True)
        return latent, [a[:, :, 0, 1:] for a in attention]       # per block (B, heads, P)

    def program(params, keys):
        def policy(state, t):
            obs = state.obs
            latent, rows = readout(params, obs)
            mean, _ = nets.actor(params, latent)
            _, mirrored = readout(params, {**obs, "goal": mirrored_goal(obs["goal"], jnp)})
            _, swapped = readout(params, {**obs, "goal": swapped_goal(obs["goal"], jnp)})
            aux = {"readout": rows[-1], "readout_blocks": jnp.stack(rows, axis=1),
                   "readout_mirrored": mirrored[-1], "readout_swapped": swapped[-1]}
            return distributions.deterministic_action(mean), aux

        def record(state, aux):
            return {"frame": frame_stack.newest(state.obs["image"], ch), "goal": state.obs["goal"],
                    "goal_swapped": swapped_goal(state.obs["goal"], jnp), **aux}

        return run_episodes(env, keys, max_steps, policy, record)

    compiled = jax.jit(program, **(jit_options or {}))

    def run(params, keys):
        out = jax.tree_util.tree_map(np.asarray, compiled(params, keys))
        episodes = []
        for e in range(keys.shape[0]):
            n = int(out["steps"][e])
            frames = out["frame"][:n, e]
            episodes.append({
                "frames": np.repeat(frames, 3, -1) if frames.shape[-1] == 1 else frames,
                "goal": out["goal"][:n, e], "goal_swapped": out["goal_swapped"][:n, e],
                "outcome": int(out["outcome"][e]),
                **{k: out[k][:n, e] for k in ("readout", "readout_blocks", "readout_mirrored",
                                             "readout_swapped")}})
        return episodes

    return run


def episode_metrics(ep: dict) -> dict:
    """Frame means of one episode: Gini / Shannon of the head-averaged map ("map"), per head
    and their head mean (eval.attention.concentration) of the last block, the same per block
    (head-averaged map), and the goal sensitivity (TV distance of the head-averaged map, and
    per head) for the mirrored and the swapped goal. NaN-free for an episode of >= 1 frame."""
    c = att.concentration(ep["readout"])
    blocks = att.concentration(ep["readout_blocks"])
    out = {"frames": int(len(ep["readout"]))}
    for name in ("gini", "shannon"):
        out[f"{name}_map"] = float(np.mean(c[name]["map"]))
        out[f"{name}_per_head"] = np.mean(c[name]["per_head"], axis=0).tolist()
        out[f"{name}_head_mean"] = float(np.mean(c[name]["head_mean"]))
        out[f"{name}_map_per_block"] = np.mean(blocks[name]["map"], axis=0).tolist()
    for other in ("mirrored", "swapped"):
        q = ep[f"readout_{other}"]
        out[f"tv_{other}"] = float(np.mean(att.tv_distance(ep["readout"].mean(-2), q.mean(-2))))
        out[f"tv_{other}_per_head"] = np.mean(att.tv_distance(ep["readout"], q), axis=0).tolist()
    return out


def agent_metrics(episodes: list[dict]) -> dict:
    """One agent's values: the mean over its episodes of every `episode_metrics` entry, and
    the per-episode head-averaged-map Gini / Shannon (the paper's table: one value per episode)."""
    per = [episode_metrics(ep) for ep in episodes if len(ep["readout"])]
    out = {"episodes": len(per),
           "gini_per_episode": [m["gini_map"] for m in per],
           "shannon_per_episode": [m["shannon_map"] for m in per]}
    for key in per[0] if per else ():
        if key != "frames":
            out[key] = np.mean([m[key] for m in per], axis=0).tolist()
    return out


def goal_figure(ep: dict, grid, path, frame: int = 0, title: str = ""):
    """PNG of one frame (image fixed) under its own, the mirrored and the swapped goal: per row
    camera | goal | the last block's head-averaged readout attention, with the TV distance to
    the first row in the title. Returns the path."""
    frame = min(frame, len(ep["readout"]) - 1)
    image, goal = ep["frames"][frame], ep["goal"][frame]
    own = ep["readout"][frame].mean(0)
    rows = [{"image": image, "goal": goal, "values": own, "grid": grid,
             "title": f"{title}\nits goal".strip()}]
    for other, g in (("mirrored", mirrored_goal(goal[None])[0]),
                     ("swapped", ep["goal_swapped"][frame])):
        values = ep[f"readout_{other}"][frame].mean(0)
        tv = float(att.tv_distance(own, values))
        rows.append({"image": image, "goal": g, "values": values, "grid": grid,
                     "title": f"{other} goal\nTV {tv:.3f}"})
    return att.save_attention_grid(rows, path)
