"""Export an actor (encoder + head) to a policy file for `gtrl_jax.runtime.inference`, and its JAX twin.

The file format is gtrl_jax/runtime/policy_file.py's: one float32 array per parameter under its
'/'-joined Flax name ('encoder/block_0/qkv/kernel', 'actor/mean/bias', ...) and a `__meta__`
entry with the format name and version, the full ModelConfig, the image size, channels,
frame stack, goal normaliser λ, the action mapping (v_max, ω_max) and the source.
`train.policies.jax_policy(run_dir)` builds the JAX twin of a run's checkpoint.
"""
from __future__ import annotations

import dataclasses
import datetime

import jax
import numpy as np

from gtrl_common.atomic import write_atomic
from gtrl_common.errors import GTRLError
from gtrl_jax.runtime import inference, policy_file
from gtrl_jax.model_config import ModelConfig
from gtrl_jax.networks import make_networks


def flatten(tree, prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dict of arrays -> {'a/b/c': np.ndarray}."""
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) or hasattr(value, "items"):
            out.update(flatten(value, name + "/"))
        else:
            out[name] = np.asarray(value, dtype=np.float32)
    return out


def write_policy_file(path, arrays: dict, meta: dict) -> None:
    """Write a policy file (policy_file.payload) at `path`, atomically, in the umask's mode."""
    try:
        data = policy_file.payload(arrays, meta)
    except policy_file.PolicyFileError as e:
        raise GTRLError(f"{e} {str(path)!r}") from None
    write_atomic(path, lambda f: np.savez(f, **data), suffix=".npz")


def export_policy(params, model_cfg: ModelConfig, out_path, env_config,
                  source: str = "") -> dict:
    """Write the actor of `params` ({'encoder', 'actor', ...}) to `out_path`; returns the meta.

    `env_config`: the EnvConfig the policy was trained with (its image geometry, action mapping
    and goal normaliser go into the metadata: what the robot runtime must match)."""
    missing = [k for k in ("encoder", "actor") if k not in params]
    if missing:
        raise GTRLError(f"parameters lack {missing}: export needs the actor's 'encoder' and 'actor'")
    for name in ("v_max", "omega_max", "lambda_goal"):
        value = getattr(env_config, name)
        if not (np.isfinite(value) and value > 0):
            raise GTRLError(f"{name} must be a positive number, got {value!r}")
    arrays = flatten({"encoder": params["encoder"], "actor": params["actor"]})
    meta = policy_file.policy_meta(dataclasses.asdict(model_cfg), env_config,
                                   source=source)
    meta["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    try:
        policy_file.validate(meta, arrays, "refusing to export")
    except policy_file.PolicyFileError as e:
        raise GTRLError(str(e)) from None
    write_policy_file(out_path, arrays, meta)
    return meta


class JaxPolicy:
    """The JAX twin of `inference.Policy`: same `act`/`act_normalized`, from live parameters."""

    def __init__(self, params, model_cfg: ModelConfig, image_shape, *, v_max: float,
                 omega_max: float):
        self.params, self.model_cfg = params, model_cfg
        self.v_max, self.omega_max = float(v_max), float(omega_max)
        nets = make_networks(model_cfg, image_shape)
        self._act = jax.jit(lambda p, obs: nets.deterministic_action(p, obs)[0])

    def act_normalized(self, image_stack, goal) -> np.ndarray:
        obs = {"image": np.asarray(image_stack)[None], "goal": np.asarray(goal, np.float32)[None]}
        return np.asarray(self._act(self.params, obs))

    def act(self, image_stack, goal) -> tuple[float, float]:
        return inference.command(self.act_normalized(image_stack, goal), self.v_max, self.omega_max)
