"""`gtrl eval`: the paper's evaluation protocol on a trained run or checkpoint.

    gtrl eval --run runs/paper                       # newest checkpoint, the run's world
    gtrl eval --checkpoint runs/paper/checkpoints/49 --world office
    gtrl eval --run runs/demo --eval-seeds 5 --episodes 20 --json out.json

Prints a table per agent (per evaluation seed, then mean ± std) and writes JSON
(default RUN/eval/<world>_chunk<N>.json).
"""
from __future__ import annotations

import pathlib

from gtrl_jax.errors import GTRLError

NAME = "eval"
HELP = ("Evaluate trained agents with the paper's protocol (fixed start/goal sets, "
        "deterministic actions, 20 seeds x 50 episodes)")


def add_arguments(parser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", help="run folder written by `gtrl train` (its newest checkpoint)")
    src.add_argument("--checkpoint", help="one checkpoint folder, RUN/checkpoints/<chunk>")
    parser.add_argument("--world", default=None,
                        help="world to evaluate in (default: the run's training world)")
    parser.add_argument("--eval-seeds", type=int, default=20, help="evaluation seeds")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per evaluation seed")
    parser.add_argument("--agents", default="all",
                        help="comma-separated agent (training seed) indices, or 'all'")
    parser.add_argument("--json", default=None, help="where to write the JSON results")


def checkpoint_source(args):
    """(run folder, chunk or None) from --run / --checkpoint (shared with `gtrl export`)."""
    if args.run is not None:
        run_dir, chunk = pathlib.Path(args.run), None
        if not run_dir.is_dir():
            raise GTRLError(f"--run {run_dir} is not a folder")
    else:
        ck = pathlib.Path(args.checkpoint)
        if not ck.is_dir() or ck.parent.name != "checkpoints" or not ck.name.isdigit():
            raise GTRLError(f"--checkpoint {ck} is not a checkpoint folder "
                            f"(expected RUN/checkpoints/<chunk>)")
        run_dir, chunk = ck.parent.parent, int(ck.name)
    return run_dir, chunk


def _agents(spec: str, seeds: int) -> list[int]:
    if spec == "all":
        return list(range(seeds))
    try:
        agents = [int(a) for a in spec.split(",")]
    except ValueError:
        raise GTRLError(f"--agents must be 'all' or indices like 0,2; got {spec!r}") from None
    bad = [a for a in agents if not 0 <= a < seeds]
    if bad:
        raise GTRLError(f"--agents {bad} out of range: the run trained {seeds} agent(s)")
    return agents


def run(args) -> int:
    if args.eval_seeds < 1 or args.episodes < 1:
        raise GTRLError("--eval-seeds and --episodes must be >= 1")
    run_dir, chunk = checkpoint_source(args)
    results = evaluate_run(run_dir, chunk, args.world, args.eval_seeds, args.episodes,
                           args.agents, args.json)
    print(results["table"])
    print(f"gtrl eval: wrote {results['json_path']}")
    return 0


def evaluate_run(run_dir, chunk, world, eval_seeds, episodes, agents="all", json_path=None):
    """Evaluate agents of a run's checkpoint; returns {"results", "table", "json_path"}."""
    import jax

    from envs import make_env
    from eval import protocol
    from gtrl_jax.networks import make_networks
    from train import config as tc
    from train.checkpoint import Checkpoints
    from train.loop import fast_compile_options

    ckpts = Checkpoints(run_dir, read_only=True)
    params, meta = ckpts.restore_params(chunk)
    ckpts.close()
    cfg = tc.from_dict(meta["config"])
    world = world or cfg.world
    env = make_env(tc.resolve_world(world), cfg.env)
    nets = make_networks(cfg.model)
    results, labels = [], []
    for a in _agents(agents, cfg.seeds):
        agent_params = jax.tree_util.tree_map(lambda x: x[a], params)
        res = protocol.evaluate(env, nets, agent_params, world, cfg.env.max_steps, cfg.env.dt,
                                eval_seeds, episodes, fast_compile_options(cfg.fast_compile))
        res.update(agent=a, seed=cfg.seed + a, checkpoint_chunk=meta["chunk"],
                   env_steps=meta["env_steps"])
        results.append(res)
        labels.append(f"agent {a} (seed {cfg.seed + a}), chunk {meta['chunk']}, "
                      f"{meta['env_steps']} env steps")
    if json_path is None:
        out_dir = pathlib.Path(run_dir) / "eval"
        out_dir.mkdir(exist_ok=True)
        json_path = out_dir / f"{pathlib.Path(str(world)).stem}_chunk{meta['chunk']}.json"
    protocol.write_json(json_path, {"run": str(run_dir), "agents": results})
    return {"results": results, "table": protocol.format_table(results, labels),
            "json_path": str(json_path)}
