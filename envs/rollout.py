"""Run one episode per key for a batch of envs, without auto-reset: the evaluation loop that the
paper protocol (eval/protocol.py), the expert (envs/expert.py) and the planner share.

Two schedules run the same episodes (outcomes and lengths exactly; returns and paths to float
rounding, as the vmapped batches differ in width):
- all at once: every episode in its own env, a scan of max_steps (a finished env keeps its
  last state and idles until the last step);
- a queue of `slots` envs (a while loop): where an episode ends, its env starts the next
  episode of the list, until every one has run. On a CPU, whose cost is the number of env
  steps computed, this skips the idle steps of finished episodes (at demo scale the planner's
  episodes end after 16 of 60 steps on average); on an accelerator a wider batch costs little,
  and the scan of max_steps is the shorter program.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.wrappers import map_where

# Outcome codes per episode: 0 unfinished, 1 goal, 2 collision, 3 time-out.
SUCCESS, COLLISION, TIMEOUT = 1, 2, 3

QUEUE_MIN_EPISODES = 256
"""Below this many episodes the queue's while loop and resets are not worth their compile."""


def default_slots(episodes: int) -> int:
    """Envs to run `episodes` episodes on: all of them on an accelerator or for a small set,
    else a queue of an eighth of them (at least 64) on the CPU. For callers whose begin() is
    cheap beside a step (the expert's goal field is not: it runs all at once)."""
    if jax.default_backend() != "cpu" or episodes < QUEUE_MIN_EPISODES:
        return episodes
    return max(64, episodes // 8)


def run_episodes(env, keys, max_steps: int, policy, record=None, begin=None,
                 slots: int | None = None) -> dict:
    """One episode per key ((N, 2) keys), each from `begin(key)` (default `env.reset`; a
    caller's begin may add per-episode data to the state's info, which is carried along the
    episode). `policy(state, t) -> (action (B, A), aux)` acts on a batch of states, t (B,)
    being each one's step within its episode; `record(state, aux)`, if given, returns a
    per-step pytree that comes back stacked (T, N, ...) under the result (all at once only).
    Nothing past an episode's end is ever counted. Returns per-episode 'return', 'steps',
    'path_length', 'outcome', 'unfinished', 'start_pose', 'goal_xy' (+ the recorded arrays).
    `slots`: envs run at once (default, or N or more: all at once; see `default_slots`)."""
    begin = begin or env.reset
    n = keys.shape[0]
    if record is not None or slots is None or slots >= n:
        return _all_at_once(env, keys, max_steps, policy, record, begin)
    return _queue(env, keys, max_steps, policy, begin, max(1, slots))


def _advance(env, policy, state, t, active):
    """One policy + env step of a batch: (next state (finished envs frozen), done, the step's
    reward and distance driven (0 where inactive), outcome code, aux)."""
    action, aux = policy(state, t)
    nxt = jax.vmap(env.step)(state, action)
    # per-episode data a begin() put in info, which the env's step does not know, rides along
    nxt = nxt.replace(info={**{k: v for k, v in state.info.items() if k not in nxt.info},
                            **nxt.info})
    done = (nxt.done > 0) & active
    moved = jnp.linalg.norm(nxt.info["pose"][:, :2] - state.info["pose"][:, :2], axis=-1)
    code = jnp.where(nxt.info["success"] > 0, SUCCESS,
                     jnp.where(nxt.info["collision"] > 0, COLLISION, TIMEOUT))
    nxt = _where(active, nxt, state)
    return (nxt, done, jnp.where(active, nxt.reward, 0.0), jnp.where(active, moved, 0.0), code,
            aux)


def _where(mask, new, old):
    """Per env (leading axis) `new` where mask, else `old`, over a whole pytree."""
    return jax.tree_util.tree_map(
        lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def _all_at_once(env, keys, max_steps, policy, record, begin) -> dict:
    start = jax.vmap(begin)(keys)
    n = keys.shape[0]

    def step(carry, t):
        state, active, ret, length, path, outcome = carry
        nxt, done, reward, moved, code, aux = _advance(env, policy, state,
                                                       jnp.full((n,), t, jnp.int32), active)
        out = None if record is None else record(state, aux) | {"active": active}
        outcome = jnp.where(done, code, outcome)
        return (nxt, active & ~done, ret + reward, length + active.astype(jnp.int32),
                path + moved, outcome), out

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


def _queue(env, keys, max_steps, policy, begin, slots) -> dict:
    """The queue schedule: `slots` envs, each starting the next key of the list (begin() runs
    only for those envs, see envs.wrappers.map_where) when its episode ended or ran max_steps;
    at first every env is one that ended (begin is traced once)."""
    n = keys.shape[0]
    shapes = jax.eval_shape(jax.vmap(begin), keys[:slots])
    state = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    blank = lambda like: jnp.zeros((n,) + like.shape[1:], like.dtype)
    res = {"return": jnp.zeros((n,), jnp.float32), "steps": jnp.zeros((n,), jnp.int32),
           "path_length": jnp.zeros((n,), jnp.float32), "outcome": jnp.zeros((n,), jnp.int32),
           "unfinished": jnp.zeros((n,), bool), "start_pose": blank(state.info["pose"]),
           "goal_xy": blank(state.info["goal_xy"])}
    zeros, none = jnp.zeros((slots,), jnp.float32), jnp.zeros((slots,), bool)
    ints = jnp.zeros((slots,), jnp.int32)
    carry = (state, ints, ints, none, zeros, zeros, jnp.int32(0), res, ~none)

    def body(carry):
        state, idx, t, active, ret, path, upcoming, res, ended = carry
        # the envs whose episode ended take the next episodes of the list, in env order
        new_idx = upcoming + jnp.cumsum(ended, dtype=jnp.int32) - 1
        take = ended & (new_idx < n)
        fresh = map_where(begin, keys[jnp.minimum(new_idx, n - 1)], take, max(4, slots // 8))
        state = _where(take, fresh, state)
        at = jnp.where(take, new_idx, n)                      # n: out of range, dropped
        res = {**res, "start_pose": res["start_pose"].at[at].set(fresh.info["pose"], mode="drop"),
               "goal_xy": res["goal_xy"].at[at].set(fresh.info["goal_xy"], mode="drop")}
        idx, t = jnp.where(take, new_idx, idx), jnp.where(take, 0, t)
        ret, path, active = jnp.where(take, 0.0, ret), jnp.where(take, 0.0, path), active | take
        upcoming = jnp.minimum(upcoming + jnp.sum(ended, dtype=jnp.int32), n)
        # one step of every env
        state, done, reward, moved, code, _ = _advance(env, policy, state, t, active)
        ret, path = ret + reward, path + moved
        cut = active & ~done & (t + 1 >= max_steps)          # ran out of steps: unfinished
        ended = done | cut
        at = jnp.where(ended, idx, n)
        put = lambda name, v: res[name].at[at].set(v, mode="drop")
        res = {**res, "return": put("return", ret), "steps": put("steps", t + 1),
               "path_length": put("path_length", path),
               "outcome": put("outcome", jnp.where(done, code, 0)),
               "unfinished": put("unfinished", cut)}
        return state, idx, t + 1, active & ~ended, ret, path, upcoming, res, ended

    return jax.lax.while_loop(lambda c: jnp.any(c[3]) | (c[6] < n), body, carry)[7]
