"""The classical baseline (envs/planner.py, the paper's "MoveBase" with the global map off) on
the fixed evaluation set of eval/protocol.py: the same start/goal pairs as every policy.

    res = evaluate_planner(env, DWAPlanner(env), "lab", num_seeds=20, episodes=50, keep_paths=12)
    print(protocol.format_table([res], ["dwa planner"]))
    planner_figure(env, DWAPlanner(env), res, "dwa_lab.png")
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.planner import rollout
from envs.rollout import default_slots
from envs.views import top_down_map
from eval import protocol
from eval.figures import save_figure


def evaluate_planner(env, planner, world: str, num_seeds: int = 20, episodes: int = 50,
                     batch: int = 250, jit_options: dict | None = None, keep_paths: int = 0) -> dict:
    """The planner on the fixed evaluation set of `world` (mirrors eval.evaluate.evaluate_expert).

    Episodes run `batch` at a time (the last batch is padded, so one compilation serves all),
    or on a CPU all through one queue of envs (envs.rollout.default_slots).
    Returns the protocol's layout: world, num_seeds, episodes_per_seed, per_seed rows, summary
    (mean/std over seeds), plus unfinished_episodes and the start poses/goals; with keep_paths
    also 'paths': the driven poses (x, y, yaw) of the first keep_paths episodes."""
    keys = protocol.evaluation_keys(world, num_seeds, episodes).reshape(-1, 2)
    max_steps = env.config.max_steps
    # on a CPU a queue of envs (no idle steps after an episode's end) runs the whole set
    slots = keys.shape[0] if keep_paths > 0 else default_slots(keys.shape[0])

    def run(k):
        out = rollout(env, planner, k, max_steps, record_poses=keep_paths > 0, slots=slots)
        if keep_paths > 0:                       # poses episode-first, as every other array
            out["pose"] = jnp.swapaxes(out["pose"], 0, 1)
            del out["active"]
        return out

    run = jax.jit(run, **(jit_options or {}))
    out = (jax.tree_util.tree_map(np.asarray, run(keys)) if slots < keys.shape[0]
           else protocol.run_in_batches(run, keys, batch))
    res = {**protocol.result(out, world, num_seeds, episodes, env.config.dt),
           "outcome": out["outcome"].tolist()}
    if keep_paths > 0:
        # the pose before each step, then the frozen final one (a finished env keeps it)
        res["paths"] = [np.round(out["pose"][e, :out["steps"][e] + 1], 3).tolist()
                        for e in range(min(keep_paths, keys.shape[0]))]
    return res


OUTCOME_COLOURS = {1: "tab:green", 2: "tab:red", 3: "tab:orange", 0: "tab:gray"}


def planner_figure(env, planner, res: dict, path) -> None:
    """PNG at `path`: left, the world from above with the kept episodes' paths (green success,
    red collision, orange time-out; a dot at the start, a circle of the goal radius at the
    goal); right, what the planner sees at the first episode's start: its local costmap
    (move_base's costs, 0-254), this scan's end points and the goal direction."""
    import matplotlib  # start-up: matplotlib only when plotting
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # start-up: matplotlib only when plotting

    world = env.unwrapped.world
    xmin, ymin, xmax, ymax = world.bounds
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 5), gridspec_kw={"width_ratios": [1.2, 1]})
    ax.imshow(np.asarray(top_down_map(world, [], 600, numbers=False)),
              extent=(xmin, xmax, ymin, ymax))
    radius = env.unwrapped.config.goal_radius
    for e, poses in enumerate(res.get("paths", [])):
        p = np.asarray(poses)
        colour = OUTCOME_COLOURS.get(int(res["outcome"][e]), "k")
        ax.plot(p[:, 0], p[:, 1], color=colour, lw=1.3)
        ax.plot(*p[0, :2], "o", color=colour, ms=4)
        ax.add_patch(plt.Circle(res["goal_xy"][e], radius, fill=False, color=colour, lw=1))
    s = res["summary"]
    ax.set_title(f"{res['world']}: first {len(res.get('paths', []))} episodes (success "
                 f"{s['success']['mean']:.0%} of {res['num_seeds']} x {res['episodes_per_seed']})",
                 fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    pose = jnp.asarray(res["start_pose"][0], jnp.float32)
    goal = np.asarray(res["goal_xy"][0], np.float32)

    @jax.jit
    def seen(pose):
        ranges, valid = planner.scan(pose)
        pts = planner.endpoints(ranges)
        return planner.local_map(pts, valid).cost, pts, valid

    cost, pts, valid = (np.asarray(x) for x in seen(pose))
    half = planner.half
    im = bx.imshow(cost, origin="lower", extent=(-half, half, -half, half), cmap="magma_r",
                   vmin=0, vmax=254)
    bx.plot(pts[valid, 0], pts[valid, 1], ".", color="tab:cyan", ms=2, label="laser end points")
    hx, hy = 0.5 * env.unwrapped.config.footprint_length, 0.5 * env.unwrapped.config.footprint_width
    bx.add_patch(plt.Rectangle((-hx, -hy), 2 * hx, 2 * hy, fill=False, color="tab:blue", lw=1.5))
    c, s_ = np.cos(float(pose[2])), np.sin(float(pose[2]))
    d = goal - np.asarray(pose[:2])
    rel = np.array([c * d[0] + s_ * d[1], -s_ * d[0] + c * d[1]])
    bx.annotate("", xy=rel * min(1.0, (half - 0.3) / max(np.linalg.norm(rel), 1e-6)), xytext=(0, 0),
                arrowprops={"arrowstyle": "->", "color": "tab:green", "lw": 2})
    bx.set_xlim(-half, half)
    bx.set_ylim(-half, half)
    bx.set_title("local costmap at the first start (robot frame; arrow: goal)", fontsize=10)
    bx.set_xlabel("forward (m)")
    bx.set_ylabel("left (m)")
    bx.legend(loc="lower right", fontsize=8)
    fig.colorbar(im, ax=bx, fraction=0.046, label="cost")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
