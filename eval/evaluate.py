"""Evaluation of the project's policies with the paper's protocol (eval/protocol.py): the agents
of a run folder's checkpoint, an exported or imitation-only policy file, and the privileged expert.

    res = evaluate_run("runs/x", chunk=None, world="office", eval_seeds=20, episodes=50)
    res = evaluate_policy_file("policy.npz", "lab", 20, 50, preset="demo")   # = `gtrl eval FILE`
    res = evaluate_imitation("pretrain/policy.npz", "lab", env_cfg)
    res = evaluate_expert(env, expert, "lab")
"""
from __future__ import annotations

import pathlib

import jax
from tqdm import tqdm

from envs import make_env
from envs.env_config import EnvConfig
from envs.expert import rollout
from eval import protocol
from gtrl_common import dataclass_flags
from gtrl_common.errors import GTRLError
from gtrl_jax.compile_options import fast_compile_options
from gtrl_jax.networks import make_networks
from gtrl_jax.runtime import policy_file
from train.policies import load_agents, load_imitation_policy
from train.train_config import preset as get_preset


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


class _Bar:
    """A tqdm bar over every episode of an evaluation (off: nothing printed)."""

    def __init__(self, total: int, enabled: bool):
        self.bar = tqdm(total=total, unit="episode", desc="evaluating", disable=not enabled,
                        dynamic_ncols=True)

    def __enter__(self):
        return self.bar.update

    def __exit__(self, *exc):
        self.bar.close()


def evaluate_run(run_dir, chunk, world, eval_seeds, episodes, agents="all", json_path=None,
                 env_overrides: dict | None = None, progress: bool = False):
    """Evaluate agents of a run's checkpoint; returns {"results", "table", "json_path"}.
    `env_overrides`: EnvConfig fields changed from the run's own (e.g. the domain
    randomisation of envs.randomization.ranges(...), or pedestrians). `progress`: a progress
    bar over the episodes of every agent (the numbers do not depend on it)."""
    params, cfg, meta = load_agents(run_dir, chunk)
    world = world or cfg.world
    env_cfg = cfg.env
    if env_overrides:
        env_cfg = dataclass_flags.replace(env_cfg, **env_overrides)
    env = make_env(world, env_cfg)
    nets = make_networks(cfg.model, cfg.image_shape)
    results, labels = [], []
    settings = cfg.sweep_settings          # [{}] unless the run swept hyper-parameters
    chosen = agent_indices(agents, cfg.seeds)
    with _Bar(len(chosen) * eval_seeds * episodes, progress) as advance:
        evaluated = [protocol.evaluate(env, nets, jax.tree_util.tree_map(lambda x: x[a], params),
                                       world, env_cfg.max_steps, env_cfg.dt, eval_seeds, episodes,
                                       fast_compile_options(cfg.fast_compile), advance)
                     for a in chosen]
    for a, res in zip(chosen, evaluated):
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


POLICY_ENV_FIELDS = {"image_height": "image_height", "image_width": "image_width",
                     "channels": "channels", "frames": "frames", "lambda_goal": "goal_lambda",
                     "v_max": "v_max", "omega_max": "omega_max", "dt": "control_period_s",
                     "goal_radius": "goal_radius"}
"""EnvConfig field -> the policy file's metadata entry that fixes it (what the policy was
trained with: its camera geometry, goal normaliser, action mapping, control period, radius)."""


def policy_file_env(meta: dict, base, same_images: bool = False, source: str = "policy file"):
    """The EnvConfig `base` (defaults or a preset's env) with what the policy file's metadata
    fixes. `same_images`: refuse a `base` whose image geometry differs from the file's (a
    preset's env that renders other images is the env of another policy)."""
    try:
        fields = {name: type(getattr(base, name))(meta[key])
                  for name, key in POLICY_ENV_FIELDS.items() if meta.get(key) is not None}
    except (TypeError, ValueError) as e:
        raise GTRLError(f"{source}: malformed metadata ({e}); export it again") from None
    clash = [f"{k} {fields[k]} vs {getattr(base, k)}" for k in policy_file.IMAGE_FIELDS
             if k in fields and fields[k] != getattr(base, k)]
    if same_images and clash:
        raise GTRLError(f"{source} reads other images than this env renders (file vs env: "
                        f"{'; '.join(clash)}): choose the preset it was trained with, or none")
    return dataclass_flags.replace(base, **fields)


def evaluate_policy_file(path, world: str | None, eval_seeds: int, episodes: int,
                         json_path=None, env_overrides: dict | None = None,
                         preset: str | None = None, progress: bool = False) -> dict:
    """An exported policy file (`gtrl export`: numpy weights + metadata, as a robot has it) on
    the fixed evaluation set, run batched through its JAX twin (the same networks as training);
    returns {"results", "table", "json_path"} like `evaluate_run`. The env: `preset`'s env and
    world (default: EnvConfig's defaults and the lab) with the file's camera geometry, goal
    normaliser, action mapping, control period and goal radius, then `env_overrides`."""
    path = pathlib.Path(path)
    nets, params, model_cfg, meta = load_imitation_policy(path)
    if preset is not None:
        cfg = get_preset(preset)
        base, world, fast = cfg.env, world or cfg.world, cfg.fast_compile
    else:
        base, world, fast = EnvConfig(), world or "lab", False
    env_cfg = policy_file_env(meta, base, preset is not None, f"policy file {str(path)!r}")
    if env_overrides:
        env_cfg = dataclass_flags.replace(env_cfg, **env_overrides)
    env = make_env(world, env_cfg)
    with _Bar(eval_seeds * episodes, progress) as advance:
        res = protocol.evaluate(env, nets, params, world, env_cfg.max_steps, env_cfg.dt,
                                eval_seeds, episodes, fast_compile_options(fast), advance)
    res.update(policy_file=str(path), source=meta.get("source", ""), preset=preset,
               env_overrides=dict(env_overrides or {}))
    label = (f"{path.name} ({meta['model'].get('encoder', meta['format'])}, "
             f"{env_cfg.image_width}x{env_cfg.image_height}"
             + (f", preset {preset}" if preset else "") + ")")
    if json_path is None:
        tag = "_changed-env" if env_overrides else ""
        json_path = path.with_name(f"{path.stem}_eval_{pathlib.Path(str(world)).stem}{tag}.json")
    protocol.write_json(json_path, {"policy": str(path), "agents": [res]})
    return {"results": [res], "table": protocol.format_table([res], [label]),
            "json_path": str(json_path)}


def evaluate_imitation(path, world: str, env_cfg, num_seeds: int = 20, episodes: int = 50,
                       jit_options: dict | None = None) -> dict:
    """A pre-trained (imitation-only) policy file on its own, with the paper's protocol.

    jit_options go to jax.jit (e.g. train.fast_compile_options(True) for tiny CPU runs)."""
    policy, params, _, _ = load_imitation_policy(path)
    env = make_env(world, env_cfg)
    return protocol.evaluate(env, policy, params, world, env_cfg.max_steps, env_cfg.dt,
                             num_seeds=num_seeds, episodes=episodes, jit_options=jit_options)


def evaluate_expert(env, expert, world: str, num_seeds: int = 20, episodes: int = 50,
                    batch: int = 250, jit_options: dict | None = None) -> dict:
    """The expert on the fixed evaluation set of eval/protocol.py (same start/goal pairs).

    Episodes run `batch` at a time (the last batch is padded, so one compilation serves all)."""
    keys = protocol.evaluation_keys(world, num_seeds, episodes).reshape(-1, 2)
    run = jax.jit(lambda k: rollout(env, expert, k, env.config.max_steps), **(jit_options or {}))
    out = protocol.run_in_batches(run, keys, batch)
    return protocol.result(out, world, num_seeds, episodes, env.config.dt)
