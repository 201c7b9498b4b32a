"""The paper's attention perturbation, as a rule the Flax forward pass applies.

Paper (GTRL, perturbation study): "dynamically replacing the essential attention (weights higher
than 0.995) with a moving average and 10% of the original value". Two rules on the softmax
output A (last axis = keys, the axis before it = queries), applied before A multiplies v:

    scale:    every weight a > threshold becomes factor * a          (the paper's "10%")
    average:  every weight a > threshold becomes the mean of the weights of its row that are
              NOT above the threshold, m = sum_{j: a_j <= thr} a_j / #{j: a_j <= thr},
              computed from the unperturbed row (the paper's "moving average", see below)
    topk:     the k largest weights of each row become factor * a whatever their value
              (the relative variant, for models whose attention never exceeds the threshold)

"Moving average", made stateless. For a softmax row and a threshold >= 0.5 (the paper's
0.995) at most one weight can exceed it, so m is exactly "the mean of the other weights of its
row", (1 - a) / (T - 1): the essential weight drops to the row's background level. Why not the
alternatives:
  - a temporal moving average (the running mean of that entry over the episode's steps) needs
    state carried through the rollout, one value per (env, block, head, query, key), and makes
    the policy depend on its history rather than on the observation (the `Networks` API and
    eval/protocol's rollout are stateless); it also barely perturbs an entry that is essential
    at every step, whose running mean stays near 1. Callers who keep such a mean themselves can
    still pass it to `perturb_attention(..., average=...)`;
  - a sliding mean over neighbouring keys has no meaning here: keys are tokens in the order
    [readout, patch 0, patch 1, ...] with patches row-major, so key j's index neighbours are the
    readout token or patches that wrap across image rows, not the patch's spatial neighbours.
A row whose every weight exceeds the threshold (impossible for softmax rows of T >= 2 keys
with a threshold >= 0.5) has nothing to average: its weights become 0.

Rows are NOT renormalised after either rule: the paper only says the weights are replaced, so
perturbed rows sum to less than 1 (the attended values shrink), as in eval/attention.py.
"""
from __future__ import annotations

import dataclasses
import numbers
from typing import Any

import numpy as np

from gtrl_common.errors import GTRLError, check
from gtrl_jax.encoders import registry

__all__ = ["AttentionPerturbation", "perturb_attention", "MODES", "QUERIES"]

MODES = ("scale", "average", "topk")
QUERIES = ("readout", "all")


def _row_background(w, above, xp):
    """Per row, the mean of the weights not above the threshold (0 where there are none)."""
    kept = xp.where(above, xp.zeros_like(w), w)
    count = xp.sum(xp.logical_not(above), axis=-1, keepdims=True).astype(w.dtype)
    # Summing the kept weights, not row_sum - a: no cancellation when a is close to the sum.
    return xp.sum(kept, axis=-1, keepdims=True) / xp.maximum(count, xp.ones_like(count))


def _attentive() -> str:
    """The registered encoders with attention, for messages: 'got' or 'vit'."""
    return " or ".join(repr(n) for n in registry.names() if registry.get(n).attention)


def perturb_attention(weights, threshold: float = 0.995, mode: str = "scale", factor: float = 0.1,
                      average=None, k: int = 1, *, xp: Any = np):
    """The paper's perturbation of softmax attention weights (any shape, last axis = keys).

    mode="scale": every weight > threshold becomes factor * weight.
    mode="average": every weight > threshold becomes `average` at the same position when given
        (an array broadcastable to `weights`, e.g. a running mean the caller keeps over an
        episode), else the stateless rule of the module docstring: the mean of the row's
        weights that are not above the threshold.
    mode="topk": the k largest weights of each row (ties broken by lowest key index) become
        factor * weight whatever their value, `threshold` unused (numpy >= 2 for the stable
        argsort).
    Rows are NOT renormalised (the paper only says the weights are replaced). `xp` is numpy or
    jax.numpy; only xp.where selects values (no Python branching on array values), so it runs
    inside a jitted Flax forward pass. GTRLError (a ValueError) for a bad mode or k.
    """
    w = xp.asarray(weights)
    if mode == "scale":
        return xp.where(w > threshold, factor * w, w)
    if mode == "average":
        above = w > threshold
        value = (_row_background(w, above, xp) if average is None
                 else xp.asarray(average, dtype=w.dtype))
        return xp.where(above, value, w)
    if mode == "topk":
        check(1 <= k <= w.shape[-1], f"k must be in 1..{w.shape[-1]} (keys per row), got {k}")
        rank = xp.argsort(xp.argsort(-w, axis=-1, stable=True), axis=-1, stable=True)
        return xp.where(rank < k, factor * w, w)
    raise GTRLError(f"mode must be 'scale', 'average' or 'topk', got {mode!r}")


@dataclasses.dataclass(frozen=True)
class AttentionPerturbation:
    """Which perturbation the GoT / ViT blocks apply to their softmax attention.

    mode, threshold, factor, k: as `perturb_attention` (the stateless average rule).
    blocks: indices of the blocks to perturb (0-based); None = every block.
    query: "all" perturbs every query row; "readout" only row 0, the goal / class token's
        attention, the row the latent is read from (needs a readout token: not mean-pool ViT).
    Frozen and hashable: it is a static field of the Flax modules, so each distinct rule is its
    own compiled program and None leaves the program exactly as without perturbation.
    """
    mode: str
    threshold: float = 0.995
    factor: float = 0.1
    k: int = 1
    blocks: tuple[int, ...] | None = None
    query: str = "all"

    def __post_init__(self):
        check(self.mode in MODES, f"perturbation mode must be one of {MODES}, got {self.mode!r}")
        check(self.query in QUERIES,
              f"perturbation query must be one of {QUERIES}, got {self.query!r}")
        check(isinstance(self.k, numbers.Integral) and self.k >= 1, f"perturbation k must be >= 1, got {self.k!r}")
        for name in ("threshold", "factor"):
            value = getattr(self, name)
            check(isinstance(value, numbers.Real) and np.isfinite(value),
                  f"perturbation {name} must be a finite number, got {value!r}")
        if self.blocks is not None:
            # A list would make the dataclass unhashable (a Flax module field must hash).
            object.__setattr__(self, "blocks", tuple(int(b) for b in self.blocks))

    def applies_to(self, block: int) -> bool:
        """Whether block `block` (0-based) is perturbed."""
        return self.blocks is None or block in self.blocks

    def check_model(self, cfg, kind: str) -> None:
        """GTRLError unless this rule fits an encoder of `kind` built from ModelConfig `cfg`."""
        encoder = registry.get(kind)
        check(encoder.attention,
              f"attention perturbation needs an encoder with attention ({_attentive()}); the "
              f"{kind!r} encoder has no attention")
        bad = [b for b in self.blocks or () if not 0 <= b < cfg.blocks]
        check(not bad, f"perturbation blocks {bad} out of range: the model has {cfg.blocks} "
                       f"block(s), indices 0..{cfg.blocks - 1}")
        check(not (self.query == "readout" and not encoder.readout_token(cfg)),
              f"perturbation query 'readout' needs a readout token; the {kind!r} encoder with "
              f"this config has none (use query='all', encoder 'got' or vit_pool='cls')")

    def __call__(self, attention, xp: Any = None):
        """Perturbed (..., T, T) attention (query axis -2), with jax.numpy unless told."""
        if xp is None:      # start-up: numpy users (eval/attention.py) need no jax
            import jax.numpy as xp
        rule = lambda a: perturb_attention(a, self.threshold, self.mode, self.factor, k=self.k,
                                           xp=xp)
        if self.query == "all":
            return rule(attention)
        return xp.concatenate([rule(attention[..., :1, :]), attention[..., 1:, :]], axis=-2)
