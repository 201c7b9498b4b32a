"""numpy-only policy runtime for the robot: load a `gtrl export` file and act.

    from gtrl_jax.runtime.inference import load
    policy = load("policy.npz")
    v, omega = policy.act(image_stack, goal)       # uint8 (H, W, 3·K), float32 (2,)
    a = policy.act_normalized(image_stack, goal)   # the raw action tanh(mean) in [-1, 1]^2

Imports numpy and the standard library only (with the encoder files it finds through the
registry, gtrl_jax/encoders: a robot installs the project without extras, or copies
gtrl_jax/__init__.py, gtrl_jax/runtime/ and gtrl_jax/encoders/). Safety: `load` refuses files whose
metadata has a field of the wrong type or range, whose weights do not fit their metadata or
are not finite, or whose folded weights or actions on a black and a white image are not
finite (weights that overflow float32 once multiplied out); `act` refuses goals outside the goal state's range
(metres instead of the normalised d̂, say) and raises rather than return a non-finite or
out-of-range command, so `RobotLoop` stops the robot instead of driving it.

Fold once, then run: `weight_folding.fold` multiplies the exported weights out once, in
float64, at load (exact algebra: each encoder's fold, gtrl_jax/encoders/); `Policy` runs the
Flax actor's forward pass on the folded arrays in float32: the encoder's fast pass
(`folded.encoder.encode`: for GoT and ViT gtrl_jax/encoders/transformer.py, with its run-time
shortcuts), then the actor head. gtrl_jax/runtime/reference_forward.py is the same function
written plainly; the tests hold the two together.
"""
from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from gtrl_jax.encoders.transformer import gelu_odd_part, odd_gelu_
from gtrl_jax.runtime import policy_file, weight_folding

__all__ = ["load", "probe", "Policy", "gelu", "command", "GOAL_RANGE"]

# The goal state's range (eqs. 16–18): d̂ = min(d / λ, 1) ∈ [0, 1], Δφ̂ = Δφ / π ∈ [−1, 1].
GOAL_RANGE = ((0.0, 1.0), (-1.0, 1.0))
_GOAL_TOLERANCE = 1e-5   # float32 rounding of a value computed at the boundary


# --- numerics -------------------------------------------------------------------------

def gelu(x, exact: bool = True) -> np.ndarray:
    """GELU of float32 x (a new array): erf form if `exact`, else the tanh approximation
    (the runtime's folded GELU, gtrl_jax/encoders/transformer.py)."""
    x = np.asarray(x, dtype=np.float32)
    alpha, r = gelu_odd_part(exact)
    y = x * np.float32(alpha)
    with np.errstate(over="ignore"):  # R(|y|) overflows to inf for |x| ≳ 1e5: tanh(inf) = 1
        odd = odd_gelu_(y, r, np.empty_like(y))
    return np.float32(0.5) * x + np.float32(0.5 / alpha) * odd


def command(action, v_max: float, omega_max: float) -> tuple[float, float]:
    """The env's action mapping: v = (a0 + 1)/2 · v_max, ω = a1 · ω_max (a clipped to [-1, 1])."""
    if len(action) != 2:
        raise ValueError(f"action must be (a_v, a_omega), got {len(action)} values")
    if not all(math.isfinite(float(a)) for a in action):
        raise FloatingPointError(f"action {list(action)} is not finite: no command for it")
    a0, a1 = (min(max(float(a), -1.0), 1.0) for a in action)
    return (a0 + 1.0) * 0.5 * v_max, a1 * omega_max


# --- loading --------------------------------------------------------------------------

def load(path) -> "Policy":
    """Load a policy written by `gtrl export`: read and check the file, fold the weights once,
    then run. Raises `policy_file.PolicyFileError` (a ValueError) if it is not one, if a
    metadata field has the wrong type or range, if any weight's shape disagrees with its
    metadata, if any weight is NaN/inf, or if the folded weights or the actions for a black
    and a white image are not finite (weights that overflow float32 once multiplied out)."""
    source = repr(os.fspath(path))
    meta, arrays = policy_file.read(path)
    policy_file.validate(meta, arrays, source)
    with np.errstate(over="ignore", invalid="ignore"):   # overflow is checked for just below
        folded = weight_folding.fold(meta, arrays)
    bad = _non_finite(folded)
    if bad:
        raise policy_file.PolicyFileError(
            f"{source}: the weights overflow float32 once multiplied out at load ({bad} is not "
            f"finite): refusing a policy that cannot produce a finite command; its weights are "
            f"damaged or far outside a trained network's range")
    policy = Policy(meta, folded)
    probe(policy, source)
    return policy


def _non_finite(tree, name: str = "") -> str | None:
    """The name of the first array with a NaN or inf in nested dataclasses (their fields, not
    their work buffers), dicts and lists of arrays, or None."""
    if dataclasses.is_dataclass(tree) and not isinstance(tree, type):
        items = ((f.name, getattr(tree, f.name)) for f in dataclasses.fields(tree))
    elif isinstance(tree, dict):
        items = tree.items()
    elif isinstance(tree, (list, tuple)):
        items = ((str(i), v) for i, v in enumerate(tree))
    else:
        is_float = isinstance(tree, np.ndarray) and np.issubdtype(tree.dtype, np.floating)
        return name if is_float and not np.isfinite(tree).all() else None
    for key, value in items:
        found = _non_finite(value, f"{name}.{key}" if name else str(key))
        if found:
            return found
    return None


def probe(policy: "Policy", source: str = "policy") -> None:
    """PolicyFileError unless the policy acts finitely on a black image with the goal state
    (0, 0) and on a white one with the goal at the range's corner (1, 1)."""
    shape = (policy.height, policy.width, policy.in_channels)
    for fill, goal in ((0, (0.0, 0.0)), (255, (1.0, 1.0))):
        try:
            with np.errstate(all="ignore"):
                policy.act(np.full(shape, fill, np.uint8), np.array(goal, np.float32))
        except FloatingPointError as e:
            raise policy_file.PolicyFileError(
                f"{source}: a forward pass on a {'black' if fill == 0 else 'white'} image "
                f"(goal {goal}) is not finite ({e}): its weights are damaged or overflow "
                f"float32; refusing to load it") from None


class Policy:
    """Deterministic actor: tanh(mean(obs)) and the env's (v, ω) mapping.

    Reuses work buffers between calls (for speed), so one Policy serves one thread."""

    def __init__(self, meta: dict, folded: weight_folding.Folded):
        self.meta, self.folded = meta, folded
        self.kind, self.encoder = folded.kind, folded.encoder
        self.height, self.width, self.in_channels = folded.height, folded.width, folded.in_channels
        self.v_max, self.omega_max = float(meta["v_max"]), float(meta["omega_max"])
        self.actor_hidden = folded.actor_hidden
        self.mean_w, self.mean_b = folded.mean_w, folded.mean_b

    # -- forward ------------------------------------------------------------------------
    def _check(self, image_stack, goal):
        image = np.asarray(image_stack)
        want = (self.height, self.width, self.in_channels)
        if image.dtype != np.uint8:
            raise ValueError(f"image_stack must be uint8 raw pixels, got {image.dtype}")
        if image.shape != want:
            raise ValueError(f"image_stack must have shape {want} (H, W, channels·frames), "
                             f"got {image.shape}")
        goal = np.asarray(goal, dtype=np.float32)
        if goal.shape != (2,):
            raise ValueError(f"goal must be (d̂, Δφ̂) of shape (2,), got {goal.shape}")
        if not np.isfinite(goal).all():
            raise ValueError(f"goal {goal} is not finite: refusing to act on it")
        for value, (low, high), name in zip(goal, GOAL_RANGE, ("d_hat", "dphi_hat")):
            if not low - _GOAL_TOLERANCE <= value <= high + _GOAL_TOLERANCE:
                raise ValueError(f"goal {goal.tolist()}: {name} = {value:g} lies outside "
                                 f"[{low:g}, {high:g}]; pass the normalised goal state "
                                 f"goal_state(pose, goal_xy) (gtrl_jax.runtime.robot), not metres "
                                 f"or radians")
        return image, goal

    def act_normalized(self, image_stack, goal) -> np.ndarray:
        """tanh(mean): the deterministic action in [-1, 1]^2 (float32 (2,))."""
        image, goal = self._check(image_stack, goal)
        x = self.encoder.encode(image, goal)
        for w, b in self.actor_hidden:
            x = np.maximum(x @ w + b, 0.0)
        action = np.tanh(x @ self.mean_w + self.mean_b).astype(np.float32)
        if not (np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)):
            raise FloatingPointError(f"the policy produced a non-finite action {action}: "
                                     f"refusing to return it (stop the robot)")
        return action

    def act(self, image_stack, goal) -> tuple[float, float]:
        """(v m/s, ω rad/s) for one observation; always finite and within ±(v_max, ω_max)."""
        return command(self.act_normalized(image_stack, goal), self.v_max, self.omega_max)
