"""Policies in and out of run folders: the pre-trained weights a run starts from, one agent
of a checkpoint, its export to a policy file and its JAX twin, and imitation policies.

    params = load_pretrained("policy.npz", cfg.model, cfg.env, template)   # a run's start
    params, cfg, meta = load_agent("runs/x", chunk=None, agent=0)         # numpy arrays
    params, cfg, meta = load_agents("runs/x", chunk=None)                 # every agent, axis 0
    meta = export_agent("runs/x", None, 0, "policy.npz")                   # = `gtrl export`
    twin = jax_policy("runs/x")                                            # JaxPolicy
    policy, params, model_cfg, meta = load_imitation_policy("pretrain/")   # policy.npz / cil.npz

Every file goes through gtrl_jax/runtime/policy_file.py; every failure is one GTRLError.
"""
from __future__ import annotations

import dataclasses
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from gtrl_common.errors import GTRLError
from gtrl_jax import cil
from gtrl_jax.export import export_policy, JaxPolicy
from gtrl_jax.model_config import ModelConfig
from gtrl_jax.networks import make_networks
from gtrl_jax.runtime import policy_file
from train import train_config
from train.checkpoint import Checkpoints

# ModelConfig fields that only shape the critic: a pre-trained actor may differ in them.
CRITIC_ONLY_FIELDS = ("critic_layout", "critic_encoder", "critic_hidden")


def _norm(value):
    return [_norm(v) for v in value] if isinstance(value, (list, tuple)) else value


def _read(path, formats=(policy_file.FORMAT,)):
    try:
        meta, arrays = policy_file.read(path, formats)
        policy_file.check_finite(arrays, repr(os.fspath(path)))
    except policy_file.PolicyFileError as e:
        raise GTRLError(str(e)) from None
    return meta, arrays


def load_pretrained(path, model_cfg, env_config, template: dict) -> dict:
    """{"encoder", "actor"} params from a policy file, checked against a run's model config and
    the image geometry of its EnvConfig `env_config` (None: the file's own, nothing to check);
    `template` (e.g. jax.eval_shape(nets.init, key)) gives the expected structure and shapes.
    NaN weights are refused here, before training could blame its learning rates."""
    path = os.fspath(path)
    meta, arrays = _read(path)
    saved = policy_file.model_fields(meta)
    defaults = dataclasses.asdict(type(model_cfg)())   # fields newer than the file: defaults
    diffs = [f"{k}: file {saved.get(k, defaults[k])!r} vs run {v!r}"
             for k, v in dataclasses.asdict(model_cfg).items()
             if k not in CRITIC_ONLY_FIELDS and _norm(saved.get(k, defaults[k])) != _norm(v)]
    if env_config is not None:
        diffs += [f"env.{k}: file {meta.get(k)!r} vs run {getattr(env_config, k)!r}"
                  for k in policy_file.IMAGE_FIELDS if meta.get(k) != getattr(env_config, k)]
    if diffs:
        raise GTRLError(f"pre-trained file {path!r} was trained with another model or camera "
                        f"({'; '.join(diffs[:4])}); use the same model and env settings")
    out = {}
    for part in ("encoder", "actor"):
        flat, treedef = jax.tree_util.tree_flatten_with_path(template[part])
        leaves = []
        for key_path, leaf in flat:
            name = part + "/" + "/".join(str(getattr(k, "key", k)) for k in key_path)
            if name not in arrays:
                raise GTRLError(f"pre-trained file {path!r} lacks parameter {name!r}")
            value = arrays[name]
            if tuple(value.shape) != tuple(leaf.shape):
                raise GTRLError(f"pre-trained file {path!r}: {name} has shape {value.shape}, "
                                f"this model needs {tuple(leaf.shape)}")
            leaves.append(np.asarray(value, np.float32))
        out[part] = jax.tree_util.tree_unflatten(treedef, leaves)
    return out


def load_agents(run_dir, chunk: int | None):
    """(params of every agent as numpy arrays with a leading agent axis, TrainConfig,
    checkpoint meta) from a run's checkpoint (the newest when chunk is None)."""
    ckpts = Checkpoints(run_dir, read_only=True)
    try:
        params, meta = ckpts.restore_params(chunk)
    finally:
        ckpts.close()
    # numpy, so that picking an agent is a view (indexing a jax array compiles a slice
    # program per parameter shape)
    return jax.tree_util.tree_map(np.asarray, params), train_config.from_dict(meta["config"]), meta


def load_agent(run_dir, chunk: int | None, agent: int):
    """(params of one agent as numpy arrays, TrainConfig, checkpoint meta) from a run's
    checkpoint (the newest when chunk is None)."""
    params, cfg, meta = load_agents(run_dir, chunk)
    if not 0 <= agent < cfg.seeds:
        raise GTRLError(f"agent/seed index {agent} out of range: the run trained {cfg.seeds} "
                        f"agent(s), indices 0..{cfg.seeds - 1}")
    return jax.tree_util.tree_map(lambda x: x[agent], params), cfg, meta


def export_agent(run_dir, chunk: int | None, agent: int, out) -> dict:
    """Export agent `agent` of a run's checkpoint (newest when chunk is None) to the policy
    file `out`; returns its metadata. Its source names the run folder by its name only
    ('paper/checkpoints/49 (agent 0, seed 0, 100000 env steps)')."""
    params, cfg, meta = load_agent(run_dir, chunk, agent)
    # the run folder's name, not its path: a shipped file must not name the machine's folders
    source = (f"{pathlib.Path(run_dir).resolve().name}/checkpoints/{meta['chunk']} (agent "
              f"{agent}, seed {cfg.seed + agent}, {meta['env_steps']} env steps)")
    return export_policy(params, cfg.model, out, cfg.env, source=source)


def jax_policy(run_dir, chunk: int | None = None, agent: int = 0):
    """The JAX twin (gtrl_jax.export.JaxPolicy) of `export_agent(run_dir, chunk, agent, ...)`."""
    params, cfg, _ = load_agent(run_dir, chunk, agent)
    return JaxPolicy(params, cfg.model, cfg.env.image_shape, v_max=cfg.env.v_max,
                     omega_max=cfg.env.omega_max)


def load_imitation_policy(path):
    """(policy object with deterministic_action, params, ModelConfig, meta) from a pre-training
    output: policy.npz (GoT/ViT/ConvNet encoder + actor) or cil.npz, or the folder holding it."""
    path = os.fspath(path)
    if os.path.isdir(path):
        found = [p for p in ("policy.npz", "cil.npz") if os.path.isfile(os.path.join(path, p))]
        if not found:
            raise GTRLError(f"{path} holds neither policy.npz nor cil.npz; pre-train first")
        path = os.path.join(path, found[0])
    meta, _ = _read(path, (policy_file.FORMAT, policy_file.CIL_FORMAT))
    shape = policy_file.image_shape(meta)
    if meta["format"] == policy_file.CIL_FORMAT:
        params, model_cfg, _ = cil.load(path)
        return cil.CILPolicy(model_cfg, shape), params, model_cfg, meta

    model_cfg = ModelConfig(**policy_file.model_fields(meta))
    nets = make_networks(model_cfg, shape)
    template = jax.eval_shape(nets.init, jax.random.PRNGKey(0))
    params = load_pretrained(path, model_cfg, None, template)   # built for the file's geometry
    return nets, jax.tree_util.tree_map(jnp.asarray, params), model_cfg, meta
