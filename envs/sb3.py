"""Stable-Baselines3 adapter: NavVectorEnv as an SB3 `VecEnv`, and a small-image extractor.

Stable-Baselines3 (and torch) come with the `sb3` extra; this module is the only place that
imports them, so `envs` and `envs.gym` work without. examples/sb3_sac.py trains SAC with it:

    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import VecMonitor
    from envs.sb3 import NavSB3VecEnv
    venv = VecMonitor(NavSB3VecEnv(8, "open_room", image_width=64, image_height=48, seed=0))
    model = SAC("MultiInputPolicy", venv, buffer_size=20_000, verbose=1)
    model.learn(50_000)          # the logger shows rollout/success_rate (info["is_success"])

NavSB3VecEnv steps all envs in one jitted vmap (NavVectorEnv's), where SB3's DummyVecEnv around
NavGymEnv copies makes one Python-level step per env. SB3's conventions: `step_wait` returns
(obs, rewards float32, dones, infos: one dict per env); a finished env restarts in the same
step, its last observation in infos[i]["terminal_observation"] and
infos[i]["TimeLimit.truncated"] = a time-out (not a goal or a collision), so the replay buffer
bootstraps through it. The info of a finished env describes the episode that ended (pose,
steps, success / is_success, collision, reward terms); reset_infos[i] the new one. Seeding as
DummyVecEnv: `venv.seed(s)` (SB3's `seed=` does it) gives env i the episodes of
`NavGymEnv(...).reset(seed=s + i)`. Wrap it in VecMonitor for episode returns and lengths
(SB3's logger, EvalCallback's evaluate_policy).

SB3's default image extractor (NatureCNN) needs 36 px a side; a smaller camera gets a
SmallImageWarning here, and SmallImageExtractor (a CombinedExtractor with a padded 2-layer
CNN) is one that takes any camera: `policy_kwargs=dict(features_extractor_class=SmallImageExtractor)`.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim, is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecEnv

from envs.gym import NavVectorEnv, warn_small_image
from gtrl_common.errors import GTRLError

class NavSB3VecEnv(VecEnv):
    """num_envs navigation envs as one SB3 VecEnv, stepped by one jitted NavVectorEnv step.

    `NavSB3VecEnv(num_envs, world="lab", config=None, render_mode=None, seed=None,
    max_episode_steps=None, **env_overrides)`: the arguments of NavVectorEnv (all envs share
    one world and config). `vector_env` is the NavVectorEnv underneath."""

    def __init__(self, num_envs: int, world="lab", config=None, render_mode: str | None = None,
                 seed: int | None = None, max_episode_steps: int | None = None, **env_overrides):
        self.vector_env = NavVectorEnv(num_envs, world, config, render_mode=render_mode,
                                       max_episode_steps=max_episode_steps, **env_overrides)
        warn_small_image(self.vector_env.env.config)
        v = self.vector_env
        super().__init__(num_envs, v.single_observation_space, v.single_action_space)
        self.metadata["render_fps"] = v.metadata["render_fps"]     # SB3's VecVideoRecorder reads it
        self._actions: np.ndarray | None = None
        if seed is not None:
            self.seed(seed)

    # ------------------------------------------------------------------ stepping

    def reset(self):
        """Start every env (with the seeds and options set since the last reset, then forgotten)."""
        obs, info = self.vector_env.reset(seed=self._reset_seed(), options=self._reset_options_batch())
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = self._per_env(info)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        """-> (obs, rewards float32, dones bool, infos): SB3's VecEnv step with its auto-reset."""
        if self._actions is None:
            raise GTRLError("step_wait() without step_async(actions): call step(actions)")
        actions, self._actions = self._actions, None
        obs, reward, terminated, truncated, info = self.vector_env.step(actions)
        dones = terminated | truncated
        infos = self._per_env(info)
        if dones.any():
            final, final_obs = info["final_info"], info["final_obs"]
            for i in np.flatnonzero(dones):
                self.reset_infos[i] = infos[i]              # the new episode's start
                ended = {k: _scalar(final[k][i]) for k in final if not k.startswith("_")}
                infos[i] = {**infos[i], **ended, "terminal_observation": final_obs[i]}
        for i, d in enumerate(infos):
            d["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, reward.astype(np.float32), dones, infos

    def _per_env(self, info: dict) -> list[dict[str, Any]]:
        """NavVectorEnv's batched info as one plain dict per env (no masks, no final_*)."""
        keys = [k for k in info if not k.startswith("_") and not k.startswith("final_")]
        return [{k: _scalar(info[k][i]) for k in keys} for i in range(self.num_envs)]

    def _reset_seed(self):
        """The seeds set by seed() for NavVectorEnv.reset: a list, or None (continue the generators)."""
        seeds = self._seeds
        if all(s is None for s in seeds):
            return None
        if any(s is None for s in seeds):
            raise GTRLError(f"seeds for some envs but not all: {seeds}; seed every env (venv.seed(s))")
        return [int(s) for s in seeds]

    def _reset_options_batch(self):
        """set_options() as NavVectorEnv's batched options (every env's or none)."""
        if not any(self._options):
            return None
        keys = set(self._options[0])
        if any(set(o) != keys for o in self._options):
            raise GTRLError("reset options for some envs but not all (or other keys): give every env "
                            "the same keys, a 'pose' and a 'goal' (set_options(dict) gives all the same)")
        return {k: np.stack([np.asarray(o[k], np.float32) for o in self._options]) for k in keys}

    # ------------------------------------------------------------------ VecEnv plumbing

    def close(self) -> None:
        self.vector_env.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        """Every env's newest camera frame (render_mode="rgb_array"; None each otherwise)."""
        frames = self.vector_env.render()
        return [None] * self.num_envs if frames is None else list(frames)

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """The attribute of the shared NavVectorEnv (the same for every env: one world, one config)."""
        value = getattr(self.vector_env, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        """Set an attribute of the shared NavVectorEnv; only for all envs at once."""
        if sorted(self._get_indices(indices)) != list(range(self.num_envs)):
            raise GTRLError(f"set_attr({attr_name!r}) for some envs only: the envs share one NavVectorEnv, "
                            "so an attribute is set for all of them (indices=None)")
        setattr(self.vector_env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        """Not per env: the envs are one batched NavVectorEnv (call venv.vector_env.METHOD instead)."""
        raise GTRLError(f"env_method({method_name!r}): the envs are one batched NavVectorEnv, not separate "
                        f"gymnasium envs; call venv.vector_env.{method_name}(...) on all of them instead")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        """No gymnasium wrapper is inside (wrap the VecEnv: VecMonitor, VecNormalize, ...)."""
        return [False for _ in self._get_indices(indices)]


def _scalar(value):
    """One env's entry of a batched info value as a Python scalar (arrays, e.g. a pose, stay arrays)."""
    value = np.asarray(value)
    if value.ndim:
        return value.copy()
    return value.item()


class SmallImageExtractor(BaseFeaturesExtractor):
    """A CombinedExtractor for cameras of any size: each image key through two padded 3x3
    stride-2 convolutions (32, 64 channels) and a linear layer to `cnn_output_dim` features;
    the other keys flattened.

    SB3's default NatureCNN needs 36 px a side; this one takes any (down to 1 px):
    `SAC("MultiInputPolicy", venv, policy_kwargs=dict(features_extractor_class=SmallImageExtractor))`.
    Images arrive channel-first (SB3's VecTransposeImage) and scaled to [0, 1]."""

    def __init__(self, observation_space: spaces.Dict, cnn_output_dim: int = 256):
        super().__init__(observation_space, features_dim=1)
        extractors, total = {}, 0
        for key, subspace in observation_space.spaces.items():
            if is_image_space(subspace):
                extractors[key] = _small_cnn(subspace, cnn_output_dim)
                total += cnn_output_dim
            else:
                extractors[key] = th.nn.Flatten()
                total += get_flattened_obs_dim(subspace)
        self.extractors = th.nn.ModuleDict(extractors)
        self._features_dim = total

    def forward(self, observations) -> th.Tensor:
        return th.cat([extractor(observations[key]) for key, extractor in self.extractors.items()], dim=1)


def _small_cnn(space: spaces.Box, features: int) -> th.nn.Module:
    """Conv(3x3, s2, pad 1) x 2 + ReLU, flatten, Linear + ReLU, for a (C, H, W) image space."""
    c = space.shape[0]
    cnn = th.nn.Sequential(th.nn.Conv2d(c, 32, 3, stride=2, padding=1), th.nn.ReLU(),
                           th.nn.Conv2d(32, 64, 3, stride=2, padding=1), th.nn.ReLU(), th.nn.Flatten())
    with th.no_grad():
        n = cnn(th.zeros((1, *space.shape))).shape[1]
    return th.nn.Sequential(cnn, th.nn.Linear(n, features), th.nn.ReLU())


__all__ = ["NavSB3VecEnv", "SmallImageExtractor"]
