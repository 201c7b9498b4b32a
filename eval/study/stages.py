"""The stages of `gtrl study`: each takes the Study and returns its JSON-ready result (figures
are written into the stage's folder). See eval/study/__init__.py for what each reproduces."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
import math
import os
import shutil
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs import make_env
from envs.expert import Expert
from eval import attention as att, goal_attention as goal_att, loop_navigation as ln, protocol
from eval.evaluate import evaluate_expert, evaluate_imitation
from eval.study import curves as curve_lib, design, stats
from eval.study.core import (LABELS, LAYOUT_LABELS, METHODS, Study, agents, read_json,
                             release_compiled, seeds_text, write_json, policy_file)
from eval.figures import boxplot, save_figure
from eval.perturbation import perturbation_boxplot, perturbation_study, RELATIVE, success_matrix
from eval.planner_eval import evaluate_planner
from gtrl_common import dataclass_flags
from gtrl_common.machine import cpu_model
from gtrl_jax import complexity as cx
from gtrl_jax.compile_options import fast_compile_options
from gtrl_jax.networks import make_networks
from gtrl_jax.runtime import frame_stack, inference
from train.run_log import read_csv, training_seconds

# The paper's numbers, beside which the study reports its own.
PAPER = {
    "efficiency_vs_vit_pct": 129.0, "efficiency_vs_convnet_pct": 86.0,
    "gini": {"got_sac": [0.927, 0.848, 0.901], "vit_sac": [0.802, 0.616, 0.695]},
    "shannon": {"got_sac": [0.896, 1.133, 0.984], "vit_sac": [1.613, 1.807, 1.545]},
    "perturb_scale_success": 0.625,
    "complexity": {"got_sac": {"mflops": 36.9, "mparams": 0.46, "inference_ms": 0.24,
                               "train_h": 3.16},
                   "vit_sac": {"mflops": 36.2, "mparams": 0.45, "inference_ms": 0.23,
                               "train_h": 3.10}},
}


def _per_seed(results: list[dict], key: str = "success") -> list[float]:
    """Per evaluation seed, the mean over agents of `key` (the boxplot's values)."""
    return np.mean([[r[key] for r in res["per_seed"]] for res in results], axis=0).tolist()


def _summary_row(results: list[dict]) -> dict:
    """Mean over agents of the protocol's summary (success ... time of successful episodes;
    NaN where no agent had a success)."""
    keys = ("success", "collision", "timeout", "return", "path_length", "time_s")
    row = {}
    for k in keys:
        v = np.array([res["summary"][k]["mean"] for res in results], float)
        row[k] = float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else math.nan
    return row


# ---- 1. methods ---------------------------------------------------------------------------

def _in_threads(fn, items: list, workers: int) -> list:
    """[fn(item) for item in items], `workers` at a time in threads of this process: each run
    is its own compiled program, so one's compile and steps overlap another's, and a worker
    takes the next item as soon as its run ends (runs of unequal length never leave a core
    idle). The compiled programs are let go when all have ended (in the main thread
    Study.trained does it after each run; here another thread may still be using them)."""
    if workers <= 1:
        return [fn(item) for item in items]
    try:
        with ThreadPoolExecutor(workers) as pool:
            return list(pool.map(fn, items))
    finally:
        release_compiled()


def _workers(study: Study, runs: int) -> int:
    return max(1, min(study.scale.parallel_methods, runs))


def _method_runs(study: Study) -> list[tuple[str, str]]:
    """(layout, method) of every training run of the methods stage, in the order they train:
    GoT-SAC and ViT-SAC under every layout first (the paper's central comparison: what a time
    budget or a kill leaves unfinished is the rest), then ConvNet-SAC and GTRL."""
    first = [(layout, m) for m in ("got_sac", "vit_sac") for layout in study.layouts]
    return first + [(layout, m) for m in METHODS if m not in ("got_sac", "vit_sac")
                    for layout in study.layouts]


def _run_record(study: Study, layout: str, name: str, run) -> dict:
    """One run's curves (against env steps and SAC updates), summary, updates per agent and
    the temperature alpha (per seed over the chunks; whether it settled)."""
    c = curve_lib.seed_curves(run)
    cfg = study.method_config(name, layout)
    rows = read_csv(f"{run}/metrics.csv")
    updates = _updates_per_chunk(rows, cfg)
    alpha = _per_seed_column(run, "alpha", c)
    settle = alpha_settled(alpha, updates, cfg.sac.alpha_lr)
    # relative to the study folder: results.json names no folder of the machine it ran on
    return {"run": os.path.relpath(run, study.out), "layout": layout, "seeds": int(c["success"].shape[0]),
            "summary": curve_lib.summary(c), "updates_per_agent": int(updates[-1]),
            "final_alpha": alpha[:, -1].tolist(), **settle,
            "train_wall_s": training_seconds(rows),
            "curves": {"env_steps": c["env_steps"].tolist(), "updates": updates.tolist(),
                       "success": c["success"].tolist(), "return": c["return"].tolist(),
                       "alpha": alpha.tolist(),
                       "success_mean": np.nanmean(c["success"], 0).tolist(),
                       "return_mean": np.nanmean(c["return"], 0).tolist()}}


def _updates_per_chunk(rows: list[dict], cfg) -> np.ndarray:
    """Cumulative SAC updates per agent at the end of each logged chunk: the run log's
    updates/s over env steps/s (both aggregated the same way) times the chunk's env steps."""
    per = [round(r["updates_per_s"] / r["steps_per_s"] * cfg.chunk_steps) if r["steps_per_s"]
           else 0 for r in rows]
    return np.cumsum(per, dtype=np.int64)


def _per_seed_column(run, key: str, curves: dict) -> np.ndarray:
    """(S, C) of one column of metrics_per_seed.csv, on the grid of `curves`."""
    rows = read_csv(f"{run}/metrics_per_seed.csv")
    steps = list(curves["env_steps"])
    seeds = sorted({int(r["seed"]) for r in rows})
    out = np.full((len(seeds), len(steps)), np.nan)
    for r in rows:
        out[seeds.index(int(r["seed"])), steps.index(r["env_steps"])] = r[key]
    return out


def alpha_settled(alpha, updates, alpha_lr: float, tail: float = 0.25,
                  limit: float = 0.25) -> dict:
    """Whether the temperature settled. alpha: (S, C) per seed and chunk; updates: (C,)
    cumulative SAC updates per agent. Adam moves log alpha by about alpha_lr per update while
    the entropy stays on one side of its target, so the seed-median log alpha's change over the
    last `tail` of the chunks, in units of alpha_lr x the updates in between, is about 1 for a
    still-falling alpha and about 0 for one that hovers: settled below `limit`."""
    a = np.nanmedian(np.asarray(alpha, float), axis=0)
    u = np.asarray(updates, float)
    if a.size < 2 or not np.isfinite(a[[0, -1]]).all() or not (a > 0).all():
        return {"alpha_settled": False, "alpha_drift_rate": None}
    k = min(a.size - 2, int(round((1 - tail) * (a.size - 1))))
    span = (u[-1] - u[k]) * alpha_lr
    rate = float(abs(np.log(a[-1]) - np.log(a[k])) / span) if span > 0 else math.inf
    return {"alpha_settled": bool(rate < limit), "alpha_drift_rate": rate}


def methods(study: Study) -> dict:
    """Learning curves of GoT-SAC, ViT-SAC, ConvNet-SAC and GTRL under every critic layout of
    the scale, the same env steps each. `table`, `curves`, `runs` and `efficiency` are the
    first layout's (the one the later stages read); `by_layout[layout][method]` holds every
    run's record (_run_record), `efficiency_by_layout` the efficiencies per layout."""
    pairs = _method_runs(study)
    runs = dict(zip(pairs, _in_threads(lambda p: study.method_run(p[1], p[0]), pairs,
                                       _workers(study, len(pairs)))))
    d = study.stage_dir("methods")
    by_layout, efficiency = {}, {}
    for layout in study.layouts:
        curves = {name: curve_lib.seed_curves(runs[layout, name]) for name in METHODS}
        by_layout[layout] = {name: _run_record(study, layout, name, runs[layout, name])
                             for name in METHODS}
        table = {name: r["summary"] for name, r in by_layout[layout].items()}
        efficiency[layout] = {
            "got_vs_vit_pct": curve_lib.efficiency(table["got_sac"], table["vit_sac"]),
            "got_vs_convnet_pct": curve_lib.efficiency(table["got_sac"], table["convnet_sac"]),
            "gtrl_vs_got_pct": curve_lib.efficiency(table["gtrl"], table["got_sac"])}
        figure = "learning_curves.png" if layout == study.layouts[0] else \
            f"learning_curves_{layout}.png"
        curve_lib.curves_figure(curves, LABELS, d / figure,
                                f"{study.world}, {study.scale.name} scale, {LAYOUT_LABELS[layout]}, "
                                f"{seeds_text(study.scale)} (training episodes, stochastic policy)")
    _updates_figure(by_layout, d / "alpha_and_updates.png",
                    f"{study.world}, {study.scale.name} scale: against SAC updates per agent")
    first = study.layouts[0]
    return {"layouts": list(study.layouts), "layout_labels": {k: LAYOUT_LABELS[k]
                                                              for k in study.layouts},
            "runs": {k: r["run"] for k, r in by_layout[first].items()},
            "table": {k: r["summary"] for k, r in by_layout[first].items()},
            "efficiency": efficiency[first], "efficiency_by_layout": efficiency,
            "paper": {"got_vs_vit_pct": PAPER["efficiency_vs_vit_pct"],
                      "got_vs_convnet_pct": PAPER["efficiency_vs_convnet_pct"]},
            "curves": {k: {key: r["curves"][key] for key in ("env_steps", "updates",
                                                              "success_mean", "return_mean")}
                       for k, r in by_layout[first].items()},
            "by_layout": by_layout, "design": design.describe(study)}


def _updates_figure(by_layout: dict, path, title: str) -> None:
    """Seed-mean success and seed-median alpha against SAC updates per agent, one line per
    method and layout (solid: the first layout, dashed: the second, ...)."""
    import matplotlib  # start-up: matplotlib only when plotting
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # start-up: matplotlib only when plotting

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for j, (layout, records) in enumerate(by_layout.items()):
        for i, (name, r) in enumerate(records.items()):
            x = r["curves"]["updates"]
            style = dict(color=f"C{i}", linestyle=("-", "--", ":", "-.")[j % 4],
                         label=f"{LABELS[name]}, {layout}")
            axes[0].plot(x, r["curves"]["success_mean"], **style)
            axes[1].plot(x, np.nanmedian(np.asarray(r["curves"]["alpha"], float), 0), **style)
    axes[0].set_ylabel("success rate (mean over seeds)")
    axes[1].set_ylabel("alpha (median over seeds)")
    axes[1].set_yscale("log")
    for ax in axes:
        ax.set_xlabel("SAC updates per agent")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


# ---- 2. boxplot ---------------------------------------------------------------------------

def _evaluate_agents(run, world: str, seeds: int, episodes: int) -> list[dict]:
    """Every agent of a finished run (its exported policies: no checkpoint needed) on
    `world`'s fixed evaluation set, one protocol result each."""
    run_agents = agents(run)
    cfg = run_agents[0][1]
    env = make_env(world, cfg.env)
    nets = make_networks(cfg.model, cfg.image_shape)
    results = []
    for a, (params, _) in enumerate(run_agents):
        res = protocol.evaluate(env, nets, params, world, cfg.env.max_steps, cfg.env.dt, seeds,
                                episodes, fast_compile_options(cfg.fast_compile))
        res.update(agent=a, seed=cfg.seed + a, env_steps=cfg.num_chunks * cfg.chunk_steps)
        results.append(res)
    return results


def _layout_key(study: Study, name: str, layout: str) -> str:
    """A method's name in a stage's kept evaluations: plain under the first layout (what the
    report reads), `<layout>_<name>` under the others."""
    return name if layout == study.layouts[0] else f"{layout}_{name}"


def _evaluate_methods(study: Study, world: str, seeds: int, episodes: int, d,
                      planner: bool = True, layouts=None) -> dict:
    """Every final policy (the four methods' agents under each of `layouts` (default: the
    first), CIL, the expert, the planner when asked) on `world`'s fixed evaluation set:
    {name: [result per agent]}, a method under a further layout as `<layout>_<name>`. Each
    one's result is kept in d/eval_<name>_<world>.json, so a stopped stage re-uses what it
    finished."""
    def kept(name, compute):
        path = d / f"eval_{name}_{_tag(world)}.json"
        if path.is_file():
            try:
                return read_json(path)["agents"]
            except (OSError, ValueError, KeyError):
                pass                    # unreadable: evaluate again
        results = compute(path)
        write_json(path, {"world": world, "seeds": seeds, "episodes": episodes, "agents": results})
        return results

    out = {}
    for layout in layouts or study.layouts[:1]:
        for name in METHODS:
            out[_layout_key(study, name, layout)] = kept(
                _layout_key(study, name, layout),
                lambda _, n=name, l=layout: _evaluate_agents(study.method_run(n, l), world,
                                                             seeds, episodes))
    cfg = study.base_config()
    jit = study.jit_options

    def cil(_):
        model = dataclass_flags.replace(study.method_config("convnet_sac").model, encoder="convnet")
        path = study.pretrained("cil", "cil", model)
        return [evaluate_imitation(path, world, cfg.env, seeds, episodes, jit_options=jit)]

    out["cil"] = kept("cil", cil)
    env = make_env(world, cfg.env)
    out["expert"] = kept("expert", lambda _: [evaluate_expert(env, Expert(env), world, seeds,
                                                            episodes, jit_options=jit)])
    if planner:
        out["dwa"] = kept("dwa", lambda _: [_planner_result(study, env, world, seeds, episodes)])
    return out


def _planner_result(study: Study, env, world, seeds, episodes):
    """The classical planner baseline (DWA on a local costmap) on the same set."""
    return evaluate_planner(env, study.planner(env), world, seeds, episodes,
                            jit_options=study.jit_options)


def _tag(world: str) -> str:
    return str(world).replace(":", "_").replace("/", "_")


def boxplot_stage(study: Study) -> dict:
    """Success boxplot over evaluation seeds and the outcome table of every final policy."""
    s = study.scale
    d = study.stage_dir("boxplot")
    evaluated = _evaluate_methods(study, study.world, s.eval_seeds, s.eval_episodes, d,
                                  layouts=study.layouts)
    further = {f"{l}_{n}": (l, n) for l in study.layouts[1:] for n in METHODS}
    label = lambda k: (f"{LABELS[further[k][1]]}, {further[k][0]} critic" if k in further
                       else LABELS[k])
    groups = {label(k): _per_seed(v) for k, v in evaluated.items()}
    boxplot(groups, d / "success_boxplot.png", "success rate per evaluation seed",
            f"{study.world}: {s.eval_seeds} seeds x {s.eval_episodes} episodes, "
            f"deterministic policies ({s.name} scale)")
    first = {k: v for k, v in evaluated.items() if k not in further}
    by_layout = {layout: {n: evaluated[_layout_key(study, n, layout)] for n in METHODS}
                 for layout in study.layouts}
    return {"per_seed_success": {k: _per_seed(v) for k, v in first.items()},
            "table": {k: _summary_row(v) for k, v in first.items()},
            "agents": {k: len(v) for k, v in first.items()},
            "layouts": list(study.layouts),
            "by_layout": {layout: {"per_seed_success": {n: _per_seed(v) for n, v in rows.items()},
                                   "table": {n: _summary_row(v) for n, v in rows.items()},
                                   "per_agent_success": {n: [r["summary"]["success"]["mean"]
                                                             for r in v] for n, v in rows.items()},
                                   "agents": {n: len(v) for n, v in rows.items()}}
                          for layout, rows in by_layout.items()}}


# ---- 3. attention -------------------------------------------------------------------------

def scenes(world: str, grid) -> list[dict]:
    """Fixed scenes (by start pose, never by picking frames) for the attention figures. In the
    lab: a T-junction with the goal behind the middle island's furniture, an open corridor, and
    a pose facing furniture with a query on an obstacle patch. Query patches follow the paper's
    (59th, 60th: bottom row, drivable floor; 34th: a middle-row patch on an obstacle), scaled
    to the grid; elsewhere the first evaluation episodes' starts."""
    rows, cols = grid
    floor = (rows - 1) * cols + cols // 2 - 1
    obstacle = (rows // 2) * cols + cols // 4
    if world == "lab":
        return [
            {"name": "T-junction, goal behind the island", "pose": (-6.2, -2.6, math.pi / 2),
             "goal": (-1.0, 3.2), "query": floor},
            {"name": "open corridor", "pose": (-3.0, -2.6, 0.0), "goal": (3.5, -2.6),
             "query": floor + 1},
            {"name": "facing furniture, query on an obstacle", "pose": (3.7, 0.4, math.pi),
             "goal": (4.5, 3.4), "query": obstacle},
        ]
    return [{"name": f"evaluation episode {i}", "pose": None, "goal": None, "query": q}
            for i, q in enumerate((floor, floor + 1, obstacle))]


def attention(study: Study) -> dict:
    """Readout attention, rollout and flow on fixed scenes; Gini and Shannon-Wiener indices of
    the readout attention (head-averaged map, per head, head mean) and its goal sensitivity
    (eval/goal_attention.py) over the frames of fixed evaluation episodes, for every agent of
    GoT-SAC, ViT-SAC and GTRL."""
    d = study.stage_dir("attention")
    out = {"definition": ("readout attention: row 0 (goal token / class token) of the last "
                          "block over the patch keys (key 0 dropped), renormalised; 'map' = "
                          "of the head-averaged map (the figures'), 'per head' = of each "
                          "head's map, 'head mean' = their mean over heads; Gini = mean "
                          "absolute difference / (2 mean); Shannon-Wiener H = -sum p ln p "
                          "(natural log); per frame, averaged over the frames of each episode, "
                          "then over episodes per agent. Goal sensitivity: the total-variation "
                          "distance of the head-averaged map when the goal is mirrored "
                          "(dphi -> -dphi) or swapped with another episode's, the image held "
                          "fixed (0: the goal does not move the attention; 1: disjoint maps)"),
           "models": {}, "paper": {"gini": PAPER["gini"], "shannon": PAPER["shannon"]}}
    recorders = {}
    for name in ("got_sac", "vit_sac", "gtrl"):
        run_agents = agents(study.method_run(name))
        params, cfg = run_agents[0]
        env = make_env(study.world, cfg.env)
        nets = make_networks(cfg.model, cfg.image_shape)
        if not goal_att.attentive(nets.config):
            out["models"][name] = {"skipped": "mean-pool ViT has no readout token"}
            continue
        jit = study.jit_options
        rows = []
        if name != "gtrl":          # the scene figures: the paper's pair (GoT-SAC, ViT-SAC)
            rows = _attention_scenes(study, env, nets, params, cfg, d / f"attention_{name}.png")
        arch = (cfg.env, nets.config, nets.image_shape)     # GoT-SAC and GTRL share a program
        if arch not in recorders:
            recorders[arch] = goal_att.readout_recorder(env, nets, cfg.env.max_steps, jit)
        keys = protocol.evaluation_keys(study.world, 1,
                                        max(2, study.scale.attention_episodes)).reshape(-1, 2)
        recorded = [recorders[arch](p, keys) for p, _ in run_agents]   # per agent, episodes
        per_agent = [goal_att.agent_metrics(episodes) for episodes in recorded]
        first = recorded[0]
        goal_att.goal_figure(first[0], cfg.model.grid, d / f"goal_swap_{name}.png",
                             title=LABELS[name])
        summary = {key: stats.interval([m[key] for m in per_agent])
                   for key in ("gini_map", "shannon_map", "gini_head_mean", "shannon_head_mean",
                               "tv_mirrored", "tv_swapped")}
        out["models"][name] = {
            "scenes": rows, "agents": len(per_agent), "per_agent": per_agent, "summary": summary,
            # agent 0, as the paper's table (one policy, one value per episode)
            "gini_per_episode": per_agent[0]["gini_per_episode"],
            "shannon_per_episode": per_agent[0]["shannon_per_episode"],
            "frames_per_episode": [len(ep["frames"]) for ep in first],
            "max_weight": float(max(np.max(ep["readout"]) for ep in first if len(ep["readout"])))}
    return out


def _attention_scenes(study: Study, env, nets, params, cfg, path) -> list[dict]:
    """The fixed scenes' readout / rollout / flow figure (one row per map) of one agent;
    returns the per-scene readout rows (per block and head)."""
    jit = study.jit_options
    encode = jax.jit(lambda p, o: nets.encode(p, o, return_attention=True), **jit)
    # one compiled reset for every scene (op by op, a reset is hundreds of tiny programs)
    reset_to, reset = jax.jit(env.reset_to, **jit), jax.jit(env.reset, **jit)
    rows, figure_rows = [], []
    keys = protocol.evaluation_keys(study.world, 1, 3).reshape(-1, 2)
    for i, scene in enumerate(scenes(study.world, cfg.model.grid)):
        if scene["pose"]:
            env.check_episode(scene["pose"], scene["goal"])   # (jit cannot check it)
            state = reset_to(keys[i], jnp.asarray(scene["pose"]), jnp.asarray(scene["goal"]))
        else:
            state = reset(keys[i])
        obs = jax.tree_util.tree_map(lambda x: x[None], state.obs)
        _, attn = encode(params, obs)
        attn = [np.asarray(a[0], np.float64) for a in attn]        # blocks x (heads, T, T)
        frame = np.asarray(frame_stack.newest(state.obs["image"], cfg.env.channels))
        frame = np.repeat(frame, 3, -1) if frame.shape[-1] == 1 else frame
        goal = np.asarray(state.obs["goal"])
        readout = att.readout_attention(attn[-1]).mean(0)
        q = 1 + scene["query"]
        rollout = att.rollout(attn)[q, 1:]
        flow = att.attention_flow(attn, output_token=q)[1:]
        for label, values, query in (("readout token, last block", readout, None),
                                     (f"rollout from patch {scene['query']}", rollout, scene["query"]),
                                     (f"flow into patch {scene['query']}", flow, scene["query"])):
            figure_rows.append({"image": frame, "goal": goal, "values": values,
                                "grid": cfg.model.grid, "query_patch": query,
                                "title": f"{scene['name']}\n{label}"})
        rows.append({"scene": scene["name"], "pose": scene["pose"], "goal": scene["goal"],
                     "query_patch": scene["query"],
                     "readout_per_block_head": [att.readout_attention(a).tolist() for a in attn]})
    att.save_attention_grid(figure_rows, path)
    return rows


# ---- 4. perturbation ----------------------------------------------------------------------

def perturbation(study: Study) -> dict:
    """GoT-SAC and GTRL, every agent, with their strongest attention weights replaced
    (eval/perturbation.py): the paper's absolute rules (weights > 0.995) and the relative one
    (the readout row's largest weight x 10 %), how often each fires, and the paired success
    drop per policy with its 95 % CI."""
    d = study.stage_dir("perturbation")
    modes = tuple(dict.fromkeys((*study.scale.perturb_modes, RELATIVE)))
    programs, policies = {}, {}
    for name in ("got_sac", "gtrl"):
        run_agents = agents(study.method_run(name))
        cfg = run_agents[0][1]
        env = make_env(study.world, cfg.env)
        res = perturbation_study(env, cfg.model, cfg.image_shape, [p for p, _ in run_agents],
                                 study.world, study.scale.perturb_seeds,
                                 study.scale.perturb_episodes, modes=modes,
                                 jit_options=study.jit_options, programs=programs)
        for mode, m in res["modes"].items():    # paired by seed, the agents as strata
            m["drop"] = stats.paired(success_matrix(res, "none"), success_matrix(res, mode))
        perturbation_boxplot(res, d / f"perturbation_boxplot_{name}.png", LABELS[name])
        policies[name] = res
    return {"policies": policies, "modes": list(modes),
            "paper": {"policy": "got_sac", "scale_success": PAPER["perturb_scale_success"]}}


# ---- 5. complexity ------------------------------------------------------------------------

def complexity(study: Study) -> dict:
    """MACs, XLA FLOPs, parameters, inference time (JAX batch 1 on this machine's default
    device; the numpy runtime on one CPU thread) and training wall time per 100 k env steps."""
    d = study.stage_dir("complexity")
    dev = jax.devices()[0]
    out = {"device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}",
           "cpu": cpu_model(), "models": {},
           "paper": PAPER["complexity"], "paper_machine": "GTX 1660 SUPER",
           "methods_trained_at_once": _workers(study, len(METHODS))}
    for name in ("got_sac", "vit_sac"):
        run = study.method_run(name)
        params, cfg = agents(run)[0]
        report = cx.model_complexity(cfg.model, cfg.image_shape)
        nets = make_networks(cfg.model, cfg.image_shape)
        rng = np.random.default_rng(0)
        image = rng.integers(0, 256, (1, *cfg.image_shape), np.uint8)
        obs = {"image": image, "goal": np.array([[0.4, 0.1]], np.float32)}
        act = jax.jit(nets.deterministic_action)
        jax_ms = _median_ms(lambda: jax.block_until_ready(act(params, obs)), study.scale.timing_calls)
        shutil.copyfile(policy_file(run, 0), d / f"{name}.npz")  # the run's exported policy
        policy = inference.load(d / f"{name}.npz")
        numpy_ms = _median_ms(lambda: policy.act_normalized(image[0], obs["goal"][0]),
                              study.scale.timing_calls)
        rows = read_csv(run / "metrics.csv")
        train_h = training_seconds(rows) / rows[-1]["env_steps"] * 1e5 / 3600
        out["models"][name] = {
            "params_actor": report["params"]["actor"], "macs_actor": report["per_sample"]["actor"]["macs"],
            # every token through every block, as the paper's model is written and counted
            "macs_actor_all_tokens": report["per_sample"]["actor"]["macs"]
            - report["per_sample"]["encoder"]["macs"]
            + report["per_sample"]["encoder_all_tokens"]["macs"],
            "xla_flops_actor": report["per_sample"]["actor"]["flops"],
            "inference_ms_jax": jax_ms, "inference_ms_numpy": numpy_ms,
            "train_hours_per_100k_steps": train_h, "train_seeds_together": cfg.seeds}
    return out


def _median_ms(fn, calls: int) -> float:
    fn()
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


# ---- 6. ablation --------------------------------------------------------------------------

def ablation(study: Study) -> dict:
    """GTRL curves for every heads x blocks combination, one seed each (each shape its own
    program: one after another, or `parallel_methods` at a time in threads)."""
    s = study.scale
    gtrl = study.method_config("gtrl")
    combos = [(heads, blocks) for blocks in s.ablation_blocks for heads in s.ablation_heads]
    configs = {(h, b): dataclass_flags.replace(study.method_config("gtrl", heads=h, blocks=b),
                                               seeds=s.ablation_seeds, total_steps=s.ablation_steps)
               for h, b in combos}

    def train(combo):
        (heads, blocks), cfg = combo, configs[combo]
        pre = "got" if cfg.model == gtrl.model else f"got_h{heads}_b{blocks}"
        return study.trained(f"ablation/gtrl_h{heads}_b{blocks}", cfg,
                             study.pretrained(pre, "got", cfg.model))

    # the methods stage's GTRL run is the combination with its sizes; the others train
    runs = {c: study.method_run("gtrl") for c in combos if configs[c] == gtrl}
    todo = [c for c in combos if c not in runs]
    runs.update(zip(todo, _in_threads(train, todo, _workers(study, len(todo)))))
    curves, table = {}, {}
    for heads, blocks in combos:
        name = f"gtrl_h{heads}_b{blocks}"
        curves[name] = curve_lib.seed_curves(runs[heads, blocks])
        cfg = configs[heads, blocks]
        size = cx.actor_size(cfg.model, cfg.image_shape)
        table[name] = {**curve_lib.summary(curves[name]), "heads": heads, "blocks": blocks,
                       "params_actor": size["params"], "macs_actor": size["macs"]}
    labels = {k: f"{v['heads']} heads x {v['blocks']} blocks" for k, v in table.items()}
    curve_lib.curves_figure(curves, labels, study.stage_dir("ablation") / "ablation_curves.png",
                            f"GTRL heads x blocks ablation, {s.ablation_seeds} seed(s) each, "
                            f"{s.ablation_steps} env steps ({s.name} scale)")
    best = max(table, key=lambda k: table[k]["auc_success"])
    return {"table": table, "fastest": best, "paper_fastest": "8 blocks x 16 heads"}


# ---- 7. generalisation --------------------------------------------------------------------

def generalisation(study: Study) -> dict:
    """The lab-trained policies, unchanged, in the unseen office and in procedural worlds."""
    s = study.scale
    d = study.stage_dir("generalisation")
    table = {}
    for world in s.general_worlds:
        # the boxplot's own set (the smoke scale's "generalisation" to the training world) is
        # read from the boxplot's evaluations: the same policies on the same episodes
        same = (world, s.general_seeds, s.general_episodes) == (study.world, s.eval_seeds,
                                                                s.eval_episodes)
        where = study.stage_dir("boxplot") if same else d
        evaluated = _evaluate_methods(study, world, s.general_seeds, s.general_episodes, where,
                                      planner=world == "office")   # (the planner: the paper's
                                                                   # unseen office only)
        table[world] = {k: _summary_row(v) for k, v in evaluated.items()}
        release_compiled()             # each world compiles every policy's rollout anew
    return {"trained_in": study.world, "seeds": s.general_seeds, "episodes": s.general_episodes,
            "table": table}


# ---- 8. loop ------------------------------------------------------------------------------

def loop(study: Study) -> dict:
    """The four-goal loop in the office (the paper's real-robot table), per method and for the
    DWA planner: distance, time, success within a minute and engagements per goal
    (eval/loop_navigation.py)."""
    world = "office"
    route = ln.LOOP_ROUTES[world]
    summaries, records, runners = {}, {}, {}
    paths, env0 = None, None
    keys = jax.random.split(jax.random.PRNGKey(2024), study.scale.loop_repetitions)
    for name in METHODS:
        params, cfg = agents(study.method_run(name))[0]
        env = make_env(world, cfg.env)
        if paths is None:          # the same env config for every method: one expert path
            paths, env0 = ln.expert_paths(env, route, jit_options=study.jit_options), env
        nets = make_networks(cfg.model, cfg.image_shape)
        arch = (cfg.env, nets.config, nets.image_shape)     # GoT-SAC and GTRL share a program
        if arch not in runners:
            def run(p, k, e=env, n=nets):
                policy = ln.obs_policy(lambda obs: n.deterministic_action(p, obs))
                return ln.run_loop(e, policy, route, k, put_back=paths)
            runners[arch] = jax.jit(run, **study.jit_options)
        records[name] = jax.tree_util.tree_map(np.asarray, runners[arch](params, keys))
        summaries[name] = ln.summarise_legs(records[name], env.dt)
    # the classical baseline on the same loop, from the same jittered starts
    dwa = ln.planner_policy(study.planner(env0))
    run = jax.jit(lambda k: ln.run_loop(env0, dwa, route, k, put_back=paths), **study.jit_options)
    records["dwa"] = jax.tree_util.tree_map(np.asarray, run(keys))
    summaries["dwa"] = ln.summarise_legs(records["dwa"], env0.dt)
    ln.loop_figure(env0.world, records, study.stage_dir("loop") / "loop_trajectories.png")
    return {"world": world, "route": {"start": list(route.start), "goals": [list(g) for g in route.goals]},
            "repetitions": study.scale.loop_repetitions,
            "table_markdown": ln.loop_table({LABELS[k]: v for k, v in summaries.items()}),
            "results": summaries}


STAGES = {"methods": methods, "boxplot": boxplot_stage, "attention": attention,
          "perturbation": perturbation, "complexity": complexity, "ablation": ablation,
          "generalisation": generalisation, "loop": loop}
