"""Wrappers: AutoReset (a NEW random start and goal every episode) and VmapWrapper.

Brax's own AutoResetWrapper swaps in the state of the first reset, so every episode of an
env would replay the same start and goal; AutoReset instead samples a fresh (start, goal)
from the step's key whenever the step ends an episode. It renders exactly once per step:
on done, the returned state's obs is the FIRST observation of the new episode (frame
repeated `frames` times), while reward, done, success, collision and truncation describe
the step that just ended (Brax's convention). The ended episode's last image is not
rendered — that would double the rendering cost; a learner that bootstraps time-outs
should drop transitions with info['truncation'] = 1, or render it where it needs it:
`autoreset_step` / `batched_autoreset_step` also return what `final_observation` needs.

`VmapWrapper(AutoReset(env))` (and the training loop, the gym vector env, `gtrl bench-env`)
step through `batched_autoreset_step`: the same numbers as vmapping AutoReset's step, but the
new episodes' draws run only for the envs that ended one.
"""
from __future__ import annotations

import functools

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
    goal, physics data and noise key, so a trainer can render its true last frame with
    `final_observation` (train/loop.py does, for time-outs, whose TD target bootstraps from it)."""
    base = env.unwrapped
    tr = base.transition(state, action)
    return _finish(base, state, tr, new_episode(base, tr.key_reset))


def final_observation(env, final):
    """The observation the ended episode would have shown next (its true s_T), from the third
    value of `autoreset_step` (one env; vmap it for a batch)."""
    base = env.unwrapped
    return base.observe(final["key"], final["pose"], final["goal_xy"], final["data"],
                        final["prev_image"], look=final["dr"], peds=final["peds"])


def batched_autoreset_step(env, states: State, actions, chunk: int | None = None):
    """`autoreset_step` over a leading env axis, with the same numbers, drawing new episodes
    only for the envs whose step ended one.

    Under vmap a per-env draw runs for every env at every step (a select keeps it only where
    done): the start/goal sampler's candidates and clearances, and the pedestrians' placement,
    cost more than the rest of a step but are needed ~1/episode-length of the time. Here the
    ended envs' reset keys are gathered `chunk` at a time (a while loop: no pass when none
    ended) and only those draws are computed."""
    base = env.unwrapped
    tr = jax.vmap(base.transition)(states, actions)
    fresh = map_where(lambda k: new_episode(base, k), tr.key_reset, tr.done > 0, chunk)
    return jax.vmap(functools.partial(_finish, base))(states, tr, fresh)


def new_episode(base: NavEnv, key):
    """(start pose, goal, domain randomisation, pedestrians) of an episode from its reset key."""
    start, goal = base.sampler.sample(key)
    return start, goal, base.draw_randomization(key), base.place_pedestrians(key, start)


def map_where(fn, xs, where, chunk: int | None = None):
    """vmap(fn)(xs) on the rows where `where` (B,) holds, zeros on the others, computing fn
    only for those rows, `chunk` per pass (default max(min(B, 4), B // 16))."""
    b = where.shape[0]
    chunk = min(b, chunk or max(min(b, 4), b // 16))
    batched = jax.vmap(fn)
    shapes = jax.eval_shape(batched, xs)
    out = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    count = jnp.sum(where, dtype=jnp.int32)
    # rows to draw first, then b (out of range: their results are dropped by the scatter)
    order = jnp.nonzero(where, size=-(-b // chunk) * chunk, fill_value=b)[0]

    def one_pass(carry):
        i, out = carry
        rows = jax.lax.dynamic_slice(order, (i * chunk,), (chunk,))
        picked = jax.tree_util.tree_map(lambda x: x[jnp.minimum(rows, b - 1)], xs)
        vals = batched(picked)
        out = jax.tree_util.tree_map(lambda o, v: o.at[rows].set(v, mode="drop"), out, vals)
        return i + 1, out

    return jax.lax.while_loop(lambda c: c[0] * chunk < count, one_pass, (0, out))[1]


def _finish(base: NavEnv, state: State, tr, fresh):
    """The rest of an AutoReset step, given the transition and a new episode's draws (used
    where the step ended one)."""
    start, goal, new_dr, new_peds = fresh
    done = tr.done > 0
    pose = jnp.where(done, start, tr.pose)
    goal = jnp.where(done, goal, state.info["goal_xy"])
    data = base.data_at(start, tr.data, where=done)
    # a new episode draws new looks and dynamics, and new pedestrians around its start
    renew = lambda new, old: None if old is None else \
        jax.tree_util.tree_map(lambda n, o: jnp.where(done, n, o), new, old)
    dr = renew(new_dr, tr.dr)
    peds = renew(new_peds, tr.peds)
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
        if isinstance(self.env, AutoReset):   # new episodes drawn only where one ended
            return batched_autoreset_step(self.env.env, state, action)[0]
        return jax.vmap(self.env.step)(state, action)
