"""Evaluation of the project's policies with the paper's protocol (eval/protocol.py): the agents
of a run folder's checkpoint, an imitation-only policy file, and the privileged expert.

    res = evaluate_run("runs/x", chunk=None, world="office", eval_seeds=20, episodes=50)
    res = evaluate_imitation("pretrain/policy.npz", "lab", env_cfg)
    res = evaluate_expert(env, expert, "lab")
"""
from __future__ import annotations

import pathlib

import jax

from eval import protocol
from gtrl_common.errors import GTRLError


def agent_indices(spec: str, seeds: int) -> list[int]:
    """'all' or comma-separated agent indices -> a list checked against the run's seeds."""
    if spec == "all":
        return list(range(seeds))
    try:
        agents = [int(a) for a in spec.split(",")]
    except ValueError:
        raise GTRLError(f"agents must be 'all' or indices like 0,2; got {spec!r}") from None
    bad = [a for a in agents if not 0 <= a < seeds]
    if bad:
        raise GTRLError(f"agents {bad} out of range: the run trained {seeds} agent(s)")
    return agents


def evaluate_run(run_dir, chunk, world, eval_seeds, episodes, agents="all", json_path=None,
                 env_overrides: dict | None = None):
    """Evaluate agents of a run's checkpoint; returns {"results", "table", "json_path"}.
    `env_overrides`: EnvConfig fields changed from the run's own (e.g. the domain
    randomisation of envs.randomization.ranges(...), or pedestrians)."""
    from envs import make_env
    from gtrl_jax.networks import make_networks
    from gtrl_jax.compile_options import fast_compile_options
    from train.policies import load_agents

    params, cfg, meta = load_agents(run_dir, chunk)
    world = world or cfg.world
    env_cfg = cfg.env
    if env_overrides:
        from gtrl_common import dataclass_flags
        env_cfg = dataclass_flags.replace(env_cfg, **env_overrides)
    env = make_env(world, env_cfg)
    nets = make_networks(cfg.model, cfg.image_shape)
    results, labels = [], []
    settings = cfg.sweep_settings          # [{}] unless the run swept hyper-parameters
    for a in agent_indices(agents, cfg.seeds):
        agent_params = jax.tree_util.tree_map(lambda x: x[a], params)
        res = protocol.evaluate(env, nets, agent_params, world, cfg.env.max_steps, cfg.env.dt,
                                eval_seeds, episodes, fast_compile_options(cfg.fast_compile))
        swept = settings[a % len(settings)]
        res.update(agent=a, seed=cfg.seed + a, checkpoint_chunk=meta["chunk"],
                   env_steps=meta["env_steps"], env_overrides=dict(env_overrides or {}),
                   **({"sweep": swept} if swept else {}))
        results.append(res)
        labels.append(f"agent {a} (seed {cfg.seed + a}"
                      + "".join(f"; {k}={v:g}" for k, v in swept.items())
                      + f"), chunk {meta['chunk']}, {meta['env_steps']} env steps")
    if json_path is None:
        out_dir = pathlib.Path(run_dir) / "eval"
        out_dir.mkdir(exist_ok=True)
        tag = "_changed-env" if env_overrides else ""
        json_path = out_dir / f"{pathlib.Path(str(world)).stem}{tag}_chunk{meta['chunk']}.json"
    protocol.write_json(json_path, {"run": str(run_dir), "agents": results})
    return {"results": results, "table": protocol.format_table(results, labels),
            "json_path": str(json_path)}


def evaluate_imitation(path, world: str, env_cfg, num_seeds: int = 20, episodes: int = 50,
                       jit_options: dict | None = None) -> dict:
    """A pre-trained (imitation-only) policy file on its own, with the paper's protocol.

    jit_options go to jax.jit (e.g. train.fast_compile_options(True) for tiny CPU runs)."""
    from envs.nav_env import make_env
    from train.policies import load_imitation_policy

    policy, params, _, _ = load_imitation_policy(path)
    env = make_env(world, env_cfg)
    return protocol.evaluate(env, policy, params, world, env_cfg.max_steps, env_cfg.dt,
                             num_seeds=num_seeds, episodes=episodes, jit_options=jit_options)


def evaluate_expert(env, expert, world: str, num_seeds: int = 20, episodes: int = 50,
                    batch: int = 250, jit_options: dict | None = None) -> dict:
    """The expert on the fixed evaluation set of eval/protocol.py (same start/goal pairs).

    Episodes run `batch` at a time (the last batch is padded, so one compilation serves all)."""
    from envs.expert import rollout

    keys = protocol.evaluation_keys(world, num_seeds, episodes).reshape(-1, 2)
    run = jax.jit(lambda k: rollout(env, expert, k, env.config.max_steps), **(jit_options or {}))
    out = protocol.run_in_batches(run, keys, batch)
    return protocol.result(out, world, num_seeds, episodes, env.config.dt)
