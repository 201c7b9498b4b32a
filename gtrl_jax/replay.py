"""On-device uint8 replay that stores every camera frame once and rebuilds K-frame stacks on sampling.

The buffer keeps one stream of *slots* per env. A slot holds one frame (the newest frame of an
observation) and its goal; a slot that ends a transition also holds the action that led to it,
the reward and the terminal flag. An episode of L transitions therefore costs L + 1 slots: one
for its first observation (step 0) and one per transition (step t = 1..L holds s_t). At sampling
time the stacks of s_{t-1} (obs) and s_t (next obs) are rebuilt from the K + 1 frames
s_{t-K} … s_t, clamped at s_0 — exactly the env's rule that a reset repeats its first frame
(both through gtrl_jax/runtime/frame_stack.py).

Because the transition slot holds the true s_t, time-outs and terminals keep their real final
observation (the auto-reset's new first observation goes to a fresh step-0 slot), so a time-out
can bootstrap from it.

`capacity` counts frame slots over all envs: with E envs each stream has capacity // E slots, and
the buffer holds capacity − (episodes in it) transitions. 100 k slots of 160×120 RGB = 5.76 GB of
frames + 25 bytes of bookkeeping per slot.

All functions are pure, shape-static and jit/vmap-friendly (vmap over seeds adds a leading axis).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from gtrl_common.errors import check
from gtrl_jax.runtime import frame_stack


@struct.dataclass
class ReplayState:
    """Per-env ring buffers of frame slots; leading axis = env."""
    frames: jax.Array    # uint8 (E, S, H, W, C): newest frame of the slot's observation
    goal: jax.Array      # float32 (E, S, G): goal state of that observation
    action: jax.Array    # float32 (E, S, A): action that led into the slot (step >= 1)
    reward: jax.Array    # float32 (E, S)
    terminal: jax.Array  # bool (E, S): episode ended in a true terminal (no bootstrap)
    step: jax.Array      # int32 (E, S): index of the slot's observation in its episode; -1 = empty
    ptr: jax.Array       # int32 (E,): next slot to write
    count: jax.Array     # int32 (E,): slots written, saturating at S
    open_: jax.Array     # bool (E,): the next insert starts an episode (write its first frame)
    stack: int = struct.field(pytree_node=False, default=4)


class Batch(NamedTuple):
    """A sampled minibatch; observations are dicts like the env's (uint8 image, float32 goal)."""
    obs: dict
    action: jax.Array
    reward: jax.Array
    terminal: jax.Array   # float32 1.0 where the TD target must not bootstrap
    next_obs: dict


def init(capacity: int, num_envs: int, frame_shape: tuple[int, int, int], goal_dim: int,
         action_dim: int, stack: int = 4) -> ReplayState:
    """Empty buffer of `capacity` frame slots split evenly over `num_envs` env streams."""
    check(isinstance(num_envs, int) and num_envs >= 1, f"num_envs must be >= 1, got {num_envs}")
    check(isinstance(stack, int) and stack >= 1, f"frame stack must be >= 1, got {stack}")
    slots = capacity // num_envs
    check(slots >= stack + 2, f"replay capacity {capacity} is too small for {num_envs} envs: "
          f"each env stream needs at least stack + 2 = {stack + 2} slots")
    check(len(frame_shape) == 3 and min(frame_shape) >= 1,
          f"frame_shape must be (H, W, C) with positive sizes, got {frame_shape}")
    e, s = num_envs, slots
    return ReplayState(
        frames=jnp.zeros((e, s, *frame_shape), jnp.uint8),
        goal=jnp.zeros((e, s, goal_dim), jnp.float32),
        action=jnp.zeros((e, s, action_dim), jnp.float32),
        reward=jnp.zeros((e, s), jnp.float32),
        terminal=jnp.zeros((e, s), jnp.bool_),
        step=jnp.full((e, s), -1, jnp.int32),
        ptr=jnp.zeros((e,), jnp.int32),
        count=jnp.zeros((e,), jnp.int32),
        open_=jnp.ones((e,), jnp.bool_),
        stack=stack,
    )


def nbytes(state: ReplayState) -> int:
    """Bytes held by the buffer's arrays."""
    return sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(state))


def _newest_frame(image: jax.Array, stack: int) -> jax.Array:
    return frame_stack.newest(image, image.shape[-1] // stack)


def _insert_stream(frames, goal, action_buf, reward_buf, terminal_buf, step, ptr, count, open_,
                   obs_image, obs_goal, action, reward, next_image, next_goal, terminal, done,
                   stack):
    """One env stream: optionally the episode's first frame, then the transition slot."""
    size = frames.shape[0]
    # Out-of-range index + mode="drop" = a write that only happens when the episode starts.
    first = jnp.where(open_, ptr, size)
    frames = frames.at[first].set(_newest_frame(obs_image, stack), mode="drop")
    goal = goal.at[first].set(obs_goal, mode="drop")
    step = step.at[first].set(0, mode="drop")
    ptr = jnp.where(open_, (ptr + 1) % size, ptr)
    count = jnp.minimum(count + open_.astype(jnp.int32), size)
    # The previous slot is the latest written one, i.e. s_{t-1} of this very episode.
    t = step[(ptr - 1) % size] + 1
    frames = frames.at[ptr].set(_newest_frame(next_image, stack))
    goal = goal.at[ptr].set(next_goal)
    action_buf = action_buf.at[ptr].set(action)
    reward_buf = reward_buf.at[ptr].set(reward)
    terminal_buf = terminal_buf.at[ptr].set(terminal)
    step = step.at[ptr].set(t)
    return (frames, goal, action_buf, reward_buf, terminal_buf, step, (ptr + 1) % size,
            jnp.minimum(count + 1, size), done)


def insert(state: ReplayState, obs: dict, action, reward, next_obs: dict, terminal, done
           ) -> ReplayState:
    """Add one transition per env (leading axis E on every argument).

    `next_obs` must be the true next observation (the final one at a time-out or terminal,
    not the auto-reset's new first observation); `terminal` marks success/collision (no
    bootstrap), `done` any episode end (terminal or time-out): the next insert then starts a
    new episode and stores its first frame from `obs`.
    """
    out = jax.vmap(functools.partial(_insert_stream, stack=state.stack))(
        state.frames, state.goal, state.action, state.reward, state.terminal, state.step,
        state.ptr, state.count, state.open_, obs["image"], obs["goal"],
        jnp.asarray(action, jnp.float32), jnp.asarray(reward, jnp.float32), next_obs["image"],
        next_obs["goal"], jnp.asarray(terminal).astype(jnp.bool_),
        jnp.asarray(done).astype(jnp.bool_))
    names = ("frames", "goal", "action", "reward", "terminal", "step", "ptr", "count", "open_")
    return state.replace(**dict(zip(names, out)))


def valid_mask(state: ReplayState) -> jax.Array:
    """bool (E, S): slots that end a transition whose whole history is still in the buffer."""
    size = state.step.shape[1]
    oldest = jnp.where(state.count >= size, state.ptr, 0)[:, None]
    age = (jnp.arange(size)[None, :] - oldest) % size          # 0 = oldest live slot
    back = jnp.minimum(state.step, state.stack)                  # slots of history the stacks need
    return (age < state.count[:, None]) & (state.step >= 1) & (age >= back)


def size(state: ReplayState) -> jax.Array:
    """Number of transitions that `sample` can draw from."""
    return jnp.sum(valid_mask(state), dtype=jnp.int32)


def sample(state: ReplayState, key: jax.Array, batch_size: int) -> Batch:
    """Uniform sample with replacement over all valid transitions of all env streams.

    Needs `size(state) >= 1` (the training loop gates updates on it); on an empty buffer the
    batch is all zeros.
    """
    num_envs, slots = state.step.shape
    flat_valid = valid_mask(state).reshape(-1).astype(jnp.int32)
    cum = jnp.cumsum(flat_valid)
    u = jax.random.randint(key, (batch_size,), 0, jnp.maximum(cum[-1], 1))
    flat = jnp.minimum(jnp.searchsorted(cum, u, side="right"), num_envs * slots - 1)
    env, slot = flat // slots, flat % slots
    t = state.step[env, slot]
    k = state.stack
    # Frames s_{t-K} .. s_t clamped at s_0 (the stacks of s_{t-1} and s_t): slot of s_u is
    # slot - (t - u).
    u_steps = frame_stack.history(t, k + 1, jnp)
    idx = (slot[:, None] - (t[:, None] - u_steps)) % slots
    frames = state.frames[env[:, None], idx]                     # (B, K+1, H, W, C)
    goals = state.goal[env[:, None], idx[:, -2:]]                # goals of s_{t-1}, s_t
    return Batch(
        obs={"image": frame_stack.from_frames(frames[:, :k], jnp), "goal": goals[:, 0]},
        action=state.action[env, slot],
        reward=state.reward[env, slot],
        terminal=state.terminal[env, slot].astype(jnp.float32),
        next_obs={"image": frame_stack.from_frames(frames[:, 1:], jnp), "goal": goals[:, 1]},
    )
