"""Wrappers: AutoReset (a NEW random start and goal every episode) and VmapWrapper.

Brax's own AutoResetWrapper swaps in the state of the first reset, so every episode of an
env would replay the same start and goal; AutoReset instead samples a fresh (start, goal)
from the step's key whenever the step ends an episode. It renders exactly once per step:
on done, the returned state's obs is the FIRST observation of the new episode (frame
repeated `frames` times), while reward, done, success, collision and truncation describe
the step that just ended (Brax's convention). The ended episode's last image is not
rendered — that would double the rendering cost; a learner that bootstraps time-outs
should drop transitions with info['truncation'] = 1 or treat them as it sees fit.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.nav_env import NavEnv, State


class Wrapper:
    """Forwards everything it does not override to the wrapped env."""

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, key) -> State:
        return self.env.reset(key)

    def step(self, state: State, action) -> State:
        return self.env.step(state, action)

    @property
    def unwrapped(self) -> NavEnv:
        return self.env.unwrapped


class AutoReset(Wrapper):
    """Step; where the step ended an episode, start a new one with a fresh start and goal.

    Wrap the single NavEnv (it uses the env's building blocks) and vmap outside:
    `jax.vmap(AutoReset(env).step)` or `VmapWrapper(AutoReset(env), batch_size)`."""

    def step(self, state: State, action) -> State:
        return autoreset_step(self.env, state, action)[0]


def autoreset_step(env, state: State, action):
    """AutoReset's step, also returning (transition, what the final observation needs).

    One render per step: where the step ended an episode the returned state already holds the
    new episode's first observation. The third value holds the ended episode's final pose,
    goal, physics data and noise key, so a trainer can render its true last frame
    (train/loop.py does, for time-outs, whose TD target bootstraps from it)."""
    base = env.unwrapped
    tr = base.transition(state, action)
    start, goal = base.sampler.sample(tr.key_reset)
    done = tr.done > 0
    pose = jnp.where(done, start, tr.pose)
    goal = jnp.where(done, goal, state.info["goal_xy"])
    data = base.data_at(start, tr.data, where=done)
    # a new episode draws new looks and dynamics, and new pedestrians around its start
    renew = lambda new, old: None if old is None else \
        jax.tree_util.tree_map(lambda n, o: jnp.where(done, n, o), new, old)
    dr = renew(base.draw_randomization(tr.key_reset), tr.dr)
    peds = renew(base.place_pedestrians(tr.key_reset, start), tr.peds)
    obs = base.observe(tr.key_noise, pose, goal, data, state.obs["image"], first=done, look=dr,
                       peds=peds)
    steps = jnp.where(done, 0, tr.steps)
    prev_dist = jnp.where(done, jnp.linalg.norm(goal - start[:2]), tr.dist)
    prev_omega = jnp.where(done, 0.0, tr.omega)
    new = base.pack(state, tr._replace(dr=dr, peds=peds), obs, data, pose, goal, steps, prev_dist, prev_omega)
    final = {"key": tr.key_noise, "pose": tr.pose, "goal_xy": state.info["goal_xy"],
             "data": tr.data, "prev_image": state.obs["image"], "dr": tr.dr, "peds": tr.peds}
    return new, tr, final


class VmapWrapper(Wrapper):
    """Batches reset/step over a leading env axis; reset takes one key (split into
    `batch_size`) or a batch of keys."""

    def __init__(self, env, batch_size: int | None = None):
        super().__init__(env)
        self.batch_size = batch_size

    def reset(self, key) -> State:
        if self.batch_size is not None:
            key = jax.random.split(key, self.batch_size)
        return jax.vmap(self.env.reset)(key)

    def step(self, state: State, action) -> State:
        return jax.vmap(self.env.step)(state, action)
