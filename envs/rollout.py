"""Run one episode per key for a batch of envs, without auto-reset: the evaluation loop that the
paper protocol (eval/protocol.py) and the expert (envs/expert.py) share."""
from __future__ import annotations

import jax
import jax.numpy as jnp

# Outcome codes per episode: 0 unfinished, 1 goal, 2 collision, 3 time-out.
SUCCESS, COLLISION, TIMEOUT = 1, 2, 3


def run_episodes(env, keys, max_steps: int, policy, record=None, start=None) -> dict:
    """Episodes from `jax.vmap(env.reset)(keys)`; `policy(state, t) -> (action (N, A), aux)`
    acts on the batched state; `record(state, aux)`, if given, returns a per-step pytree that
    comes back stacked (T, N, ...) under the result. A finished env keeps its last state, so
    nothing past an episode's end is ever counted. Returns per-episode 'return', 'steps',
    'path_length', 'outcome', 'unfinished', 'start_pose', 'goal_xy' (+ the recorded arrays).
    `start`: the already computed `jax.vmap(env.reset)(keys)`, for callers that need it first."""
    if start is None:
        start = jax.vmap(env.reset)(keys)

    def step(carry, t):
        state, active, ret, length, path, outcome = carry
        action, aux = policy(state, t)
        nxt = jax.vmap(env.step)(state, action)
        done = (nxt.done > 0) & active
        moved = jnp.linalg.norm(nxt.info["pose"][:, :2] - state.info["pose"][:, :2], axis=-1)
        ret = ret + jnp.where(active, nxt.reward, 0.0)
        path = path + jnp.where(active, moved, 0.0)
        length = length + active.astype(jnp.int32)
        code = jnp.where(nxt.info["success"] > 0, SUCCESS,
                         jnp.where(nxt.info["collision"] > 0, COLLISION, TIMEOUT))
        outcome = jnp.where(done, code, outcome)
        out = None if record is None else record(state, aux) | {"active": active}
        state = jax.tree_util.tree_map(
            lambda n, s: jnp.where(active.reshape(active.shape + (1,) * (n.ndim - 1)), n, s),
            nxt, state)
        return (state, active & ~done, ret, length, path, outcome), out

    n = keys.shape[0]
    zeros = jnp.zeros((n,), jnp.float32)
    carry = (start, jnp.ones((n,), bool), zeros, jnp.zeros((n,), jnp.int32), zeros,
             jnp.zeros((n,), jnp.int32))
    (_, active, ret, length, path, outcome), per_step = jax.lax.scan(
        step, carry, jnp.arange(max_steps))
    result = {"return": ret, "steps": length, "path_length": path, "outcome": outcome,
              "unfinished": active, "start_pose": start.info["pose"],
              "goal_xy": start.info["goal_xy"]}
    if record is not None:
        result.update(per_step)
    return result
