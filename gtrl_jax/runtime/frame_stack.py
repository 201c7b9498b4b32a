"""Frame stacks, the one rule of the image observation: the K newest frames of the episode side by
side on the channel axis, oldest first (the newest in the last C channels), the episode's first
frame standing in for the frames before it (a reset repeats it K times).

Four places build stacks, all through these functions:
- the env (envs/nav_env.py, jax.numpy) and the robot (`robot.FrameStacker`, numpy) grow a stack
  one frame at a time: `first_stack` at an episode's start, `push` after each step;
- the replay (gtrl_jax/replay.py, jax.numpy) and the demonstration datasets
  (train/demonstrations.py, numpy, and train/pretrain.py on the device) store each frame once
  and rebuild stacks on read: `history` gives the stack's frame indices, `from_frames` lays the
  gathered frames side by side.

Every function takes the array module `xp` (numpy or jax.numpy) where it makes an array and
imports nothing, so the same lines run on a robot and inside a compiled training program.

Why here, in the robot runtime: the runtime may import numpy and the standard library only (a
robot copies its files), and envs may import neither gtrl_jax's models nor train. A runtime
module that imports nothing is the one place all four may import (tests/test_layering.py: every
layer may import gtrl_jax.runtime, which imports no other layer).
"""
from __future__ import annotations


def stack_shape(frame_shape, frames: int) -> tuple[int, int, int]:
    """(H, W, C·K) of the stacks of `frames` frames of shape (H, W, C)."""
    h, w, c = frame_shape
    return int(h), int(w), int(c) * int(frames)


def first_stack(frame, frames: int, xp):
    """The stack at an episode's start: `frame` (..., H, W, C) repeated `frames` times."""
    return xp.tile(frame, (1,) * (frame.ndim - 1) + (frames,))


def push(stack, frame, channels: int, xp):
    """The stack one step on: its oldest frame out, `frame` (..., H, W, C) in as the newest."""
    return xp.concatenate([stack[..., channels:], frame], axis=-1)


def newest(stack, channels: int):
    """The newest frame (..., H, W, C) of a (..., H, W, C·K) stack."""
    return stack[..., stack.shape[-1] - channels:]


def history(step, frames: int, xp):
    """(..., frames) in-episode step indices of the frames of step `step`'s stack, oldest first:
    step − frames + 1 … step, clamped at 0 (the episode's first frame repeated)."""
    return xp.maximum(step[..., None] + xp.arange(1 - frames, 1), 0)


def from_frames(frames, xp):
    """The (..., H, W, K·C) stack of (..., K, H, W, C) frames given oldest first."""
    *lead, k, h, w, c = frames.shape
    return xp.moveaxis(frames, -4, -2).reshape(*lead, h, w, k * c)
