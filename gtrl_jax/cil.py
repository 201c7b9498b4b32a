"""The MultiModal-CIL baseline (Xiao et al. 2020, 'command input' variant): imitation only.

The paper picks the command-input architecture of MultiModal CIL and feeds the goal vector as
the command. Here (RGB only, no speed measurement in this env):

    image features = global-average-pooled ConvNet (ModelConfig conv_channels/kernel/stride)
    command        = ReLU MLP on the goal state (d_hat, dphi_hat), two layers of goal_embed_dim
    action         = tanh(MLP(concat(image features, command))) with actor_hidden ReLU layers

Unlike the GTRL encoders, the goal never enters perception: it conditions only the decision
head (the 'goal as a condition' design the paper contrasts GoT with). It has no critic and is
not trained by RL; `CILPolicy.deterministic_action` makes it usable by eval/protocol.py.
Parameters are saved as an .npz of '/'-joined names plus a `__meta__` JSON (format 'gtrl-cil').
"""
from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from gtrl_jax.runtime import policy_file
from gtrl_jax.encoders.flax_layers import Conv, Linear, check_observation, dummy_observation
from gtrl_common.errors import GTRLError
from gtrl_jax.export import flatten, write_policy_file
from gtrl_jax.model_config import ModelConfig
from gtrl_jax.networks import jit_once

FORMAT = policy_file.CIL_FORMAT


class CILNet(nn.Module):
    """obs -> action in [-1, 1]^2 (see the module docstring)."""
    cfg: ModelConfig
    image_shape: tuple[int, int, int]

    @nn.compact
    def __call__(self, obs):
        cfg = self.cfg
        image, goal = check_observation(obs, cfg, self.image_shape)
        x = image.astype(jnp.float32) / 255.0
        for i, features in enumerate(cfg.conv_channels):
            x = nn.relu(Conv(features, cfg.conv_kernel, cfg.conv_stride, name=f"conv_{i}")(x))
        feats = x.mean(axis=(1, 2))
        c = goal
        for i in range(2):
            c = nn.relu(Linear(cfg.goal_embed_dim, name=f"command_{i}")(c))
        h = jnp.concatenate([feats, c], axis=-1)
        for i, width in enumerate(cfg.actor_hidden):
            h = nn.relu(Linear(width, name=f"hidden_{i}")(h))
        return jnp.tanh(Linear(cfg.action_dim, name="action")(h))


@dataclasses.dataclass(frozen=True, eq=False)
class CILPolicy:
    """Stateless wrapper with the `init` / `deterministic_action` interface of Networks."""
    config: ModelConfig
    image_shape: tuple[int, int, int]

    @property
    def net(self) -> CILNet:
        return CILNet(self.config, tuple(self.image_shape))

    def init(self, key) -> dict:
        """Fresh parameters, in one compiled program (as Networks.init)."""
        return self._init_program(key)

    @functools.cached_property
    def _init_program(self):
        obs = dummy_observation(self.config, self.image_shape)
        return jit_once(lambda k: {"cil": self.net.init(k, obs)["params"]})

    def deterministic_action(self, params, obs):
        return self.net.apply({"params": params["cil"]}, obs)


def save(params, model_cfg: ModelConfig, path, env_config) -> None:
    """Write CIL parameters + meta to `path` (a policy file of format 'gtrl-cil', atomic);
    `env_config`: the EnvConfig of the demonstrations (see policy_file.policy_meta)."""
    meta = policy_file.policy_meta(dataclasses.asdict(model_cfg), env_config, fmt=FORMAT)
    write_policy_file(path, flatten(params), meta)


def load(path) -> tuple[dict, ModelConfig, dict]:
    """(params, ModelConfig, meta) from a file written by `save` (the image shape is
    `policy_file.image_shape(meta)`)."""
    try:
        meta, arrays = policy_file.read(path, formats=(FORMAT,))
        policy_file.check_finite(arrays, repr(str(path)))
    except policy_file.PolicyFileError as e:
        raise GTRLError(str(e)) from None
    cfg = ModelConfig(**policy_file.model_fields(meta))
    template = jax.eval_shape(CILPolicy(cfg, policy_file.image_shape(meta)).init,
                              jax.random.PRNGKey(0))
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    for key_path, leaf in flat:
        name = "/".join(str(getattr(k, "key", k)) for k in key_path)
        if name not in arrays or arrays[name].shape != leaf.shape:
            raise GTRLError(f"{path!r}: parameter {name!r} is missing or has the wrong shape")
        leaves.append(jnp.asarray(arrays[name]))
    return jax.tree_util.tree_unflatten(treedef, leaves), cfg, meta


__all__ = ["CILNet", "CILPolicy", "save", "load", "FORMAT"]
