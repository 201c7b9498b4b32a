"""numpy-only policy runtime for the robot: load a `gtrl export` file and act.

    from gtrl_jax.runtime.inference import load
    policy = load("policy.npz")
    v, omega = policy.act(image_stack, goal)       # uint8 (H, W, 3·K), float32 (2,)
    a = policy.act_normalized(image_stack, goal)   # the raw action tanh(mean) in [-1, 1]^2

Imports numpy and the standard library only (a robot copies this file, policy_file.py,
weight_folding.py and robot.py, or installs the project without extras). Safety: `load` refuses files whose
metadata has a field of the wrong type or range, whose weights do not fit their metadata or
are not finite, or whose folded weights or actions on a black and a white image are not
finite (weights that overflow float32 once multiplied out); `act` refuses goals outside the goal state's range
(metres instead of the normalised d̂, say) and raises rather than return a non-finite or
out-of-range command, so `RobotLoop` stops the robot instead of driving it.

Fold once, then run: `weight_folding.fold` multiplies the exported weights out once, in
float64, at load (exact algebra, listed there); `Policy` runs the Flax actor's forward pass
(gtrl_jax/encoders.py, gtrl_jax/networks.py) on the folded arrays in float32, with two
run-time shortcuts: GELU's odd half as 15 in-place passes over the (tokens × mlp_dim)
activation (_odd_gelu_; |error| < 1e-6 for the erf GELU), and the last block computing the
goal token's row only, since the actor reads only that token (GoT and class-token ViT;
mean-pool ViT needs all rows). gtrl_jax/runtime/reference_forward.py is the same function written
plainly; the tests hold the two together.
"""
from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

try:  # inside the package; a robot may also copy the runtime's files side by side
    from gtrl_jax.runtime import policy_file, weight_folding
except ImportError:  # pragma: no cover - the copied-files layout
    import policy_file
    import weight_folding

__all__ = ["load", "probe", "Policy", "gelu", "command", "GOAL_RANGE"]

# The goal state's range (eqs. 16–18): d̂ = min(d / λ, 1) ∈ [0, 1], Δφ̂ = Δφ / π ∈ [−1, 1].
GOAL_RANGE = ((0.0, 1.0), (-1.0, 1.0))
_GOAL_TOLERANCE = 1e-5   # float32 rounding of a value computed at the boundary


# --- numerics -------------------------------------------------------------------------

def _odd_gelu_(y, r, p):
    """y ← |y|·tanh(R(|y|)) in place (p: a work array of y's shape). The passes over the
    (tokens × mlp_dim) activation are where the runtime spends its time: 15 for erf GELU."""
    u = np.abs(y, out=y)
    if r[0] == 0:
        np.multiply(u, u, out=p)
    else:
        np.add(u, r[0], out=p)
        p *= u
    for c in r[1:]:
        if c != 0:
            p += c
        p *= u
    np.tanh(p, out=p)
    u *= p
    return u


class _OnesColumn:
    """Reused float32 (rows, width) arrays whose last column is 1: the [normalize(x), 1]
    inputs of the layers that carry a folded LayerNorm bias."""

    def __init__(self):
        self.by_shape = {}

    def get(self, rows: int, width: int):
        if (rows, width) not in self.by_shape:
            a = np.empty((rows, width), np.float32)
            a[:, -1] = 1.0
            self.by_shape[rows, width] = a
        return self.by_shape[rows, width]


def gelu(x, exact: bool = True) -> np.ndarray:
    """GELU of float32 x (a new array): erf form if `exact`, else the tanh approximation."""
    x = np.asarray(x, dtype=np.float32)
    alpha, r = weight_folding.gelu_odd_part(exact)
    y = x * np.float32(alpha)
    with np.errstate(over="ignore"):  # R(|y|) overflows to inf for |x| ≳ 1e5: tanh(inf) = 1
        odd = _odd_gelu_(y, r, np.empty_like(y))
    return np.float32(0.5) * x + np.float32(0.5 / alpha) * odd


def _normalize(x, eps, mean_vec, out=None):
    """x / sqrt(mean(x²) + eps) over the last axis: the LayerNorm of a token whose mean is
    already 0 (the runtime keeps its residual stream centred), scale and bias folded into the
    next layer (written into out[..., :-1] when given). The mean is a product with
    mean_vec = full(D, 1/D): numpy's reductions over a short last axis are slower."""
    std = np.sqrt((x * x) @ mean_vec + np.float32(eps))
    if out is None:
        return x / std[..., None]
    np.divide(x, std[..., None], out=out[..., :-1])
    return out


def _softmax_(x, axis, shift: bool = True):
    """Softmax along `axis`, in place; `shift=False` skips subtracting the max, for logits
    known to lie in [-60, 60] (exp neither overflows nor leaves the normal range)."""
    if shift:
        x -= x.max(axis=axis, keepdims=True)
    np.exp(x, out=x)
    x /= x.sum(axis=axis, keepdims=True)
    return x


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
    bad = _non_finite({f.name: getattr(folded, f.name) for f in dataclasses.fields(folded)})
    if bad:
        raise policy_file.PolicyFileError(
            f"{source}: the weights overflow float32 once multiplied out at load ({bad} is not "
            f"finite): refusing a policy that cannot produce a finite command; its weights are "
            f"damaged or far outside a trained network's range")
    policy = Policy(meta, folded)
    probe(policy, source)
    return policy


def _non_finite(tree, name: str = "") -> str | None:
    """The name of the first array in a nested dict/list of arrays with a NaN or inf, or None."""
    if isinstance(tree, dict):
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
        f = folded
        self.kind, self.pool, self.eps = f.kind, f.pool, f.eps
        self.height, self.width, self.in_channels = f.height, f.width, f.in_channels
        self.rows, self.cols = f.rows, f.cols
        self.v_max, self.omega_max = float(meta["v_max"]), float(meta["omega_max"])
        self.blocks, self.actor_hidden = f.blocks, f.actor_hidden
        self.mean_w, self.mean_b = f.mean_w, f.mean_b
        self._gelu_r = f.gelu_r
        self._normed = _OnesColumn()
        if self.kind != "convnet":
            dim = f.patch_w.shape[1]
            self.heads = f.heads
            self._mean_vec = np.full(dim, 1.0 / dim, np.float32)  # token means as a product
            self._tokens = np.zeros((f.prefix + self.rows * self.cols, dim), np.float32)
            # One work array, reused by every call (fresh half-megabyte arrays per call cost
            # page faults), holds first the float32 patches, then the MLP activation and its
            # GELU work array: sharing it keeps the per-call working set (and cache misses)
            # smaller.
            hidden = 2 * self._tokens.shape[0] * self.blocks[0]["mlp_in"].shape[1]
            self._work = np.empty(max(hidden, f.patch_w.size // dim * self.rows * self.cols),
                                  np.float32)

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

    def _patches(self, image):
        """(patches, ph·pw·channels) float32, row-major patches: one converting copy."""
        ph, row = self.height // self.rows, self.width // self.cols * self.in_channels
        out = self._work[:self.rows * self.cols * ph * row].reshape(self.rows, self.cols, ph, row)
        np.copyto(out, image.reshape(self.rows, ph, self.cols, row).transpose(0, 2, 1, 3))
        return out.reshape(self.rows * self.cols, ph * row)

    def _block(self, x, blk, first_only: bool):
        t, d = x.shape
        heads = self.heads
        n = _normalize(x, self.eps, self._mean_vec, self._normed.get(t, d + 1))
        # Every attention array is key-major, (key, head, ·): the products are plain 2-D
        # matmuls, the softmax reduces over the leading axis, and the output comes out
        # token-major (both faster in numpy than per-head stacks).
        values = n @ blk["values"]                                    # (key, (head, d))
        if first_only:  # the goal token's query row only
            logits = n @ (n[0] @ blk["query_row"]).reshape(heads, d + 1).T   # (key, head)
            x = x[:1]
        else:
            logits = (n @ blk["keys"]).reshape(t * heads, d + 1) @ n.T       # ((key, head), query)
        att = _softmax_(logits.reshape(t, -1), axis=0, shift=blk["softmax_shift"])
        x = x + att.reshape(t * heads, -1).T @ values.reshape(t * heads, d)
        tq = x.shape[0]
        n = _normalize(x, self.eps, self._mean_vec, self._normed.get(tq, d + 1))
        # The (tokens × mlp_dim) activation goes into reused buffers: fresh ones per call
        # cost page faults comparable to the matmul itself.
        w_in = blk["mlp_in"]
        h, p = self._work[:2 * tq * w_in.shape[1]].reshape(2, tq, w_in.shape[1])
        _odd_gelu_(np.matmul(n, w_in, out=h), self._gelu_r, p)
        return x + h @ blk["mlp_out"] + n @ blk["mlp_linear"]

    def _encode_transformer(self, image, goal):
        tokens = self._tokens
        np.matmul(self._patches(image), self.folded.patch_w, out=tokens[self.folded.prefix:])
        if self.kind == "got":
            np.matmul(goal, self.folded.goal_w, out=tokens[0])
        x = tokens + self.folded.token_add
        last = len(self.blocks) - 1
        for i, blk in enumerate(self.blocks):
            x = self._block(x, blk, first_only=(i == last and self.pool != "mean"))
        latent = _normalize(x.mean(axis=0) if self.pool == "mean" else x[0], self.eps,
                            self._mean_vec)
        if self.kind == "vit":
            latent = np.concatenate([latent, goal @ self.folded.goal_w + self.folded.goal_b])
        return latent

    def _encode_convnet(self, image, goal):
        x = image.astype(np.float32)
        s = self.folded.conv_stride
        for w, b, k in self.folded.convs:
            h, wd, c = x.shape
            oh, ow = (h - k) // s + 1, (wd - k) // s + 1
            st = x.strides
            cols = np.lib.stride_tricks.as_strided(
                x, (oh, ow, k, k, c), (st[0] * s, st[1] * s, st[0], st[1], st[2]), writeable=False)
            x = np.maximum(cols.reshape(oh * ow, k * k * c) @ w + b, 0.0).reshape(oh, ow, -1)
        return np.concatenate([x.mean(axis=(0, 1)), goal @ self.folded.goal_w + self.folded.goal_b])

    def act_normalized(self, image_stack, goal) -> np.ndarray:
        """tanh(mean): the deterministic action in [-1, 1]^2 (float32 (2,))."""
        image, goal = self._check(image_stack, goal)
        if self.kind == "convnet":
            x = self._encode_convnet(image, goal)
        else:
            x = self._encode_transformer(image, goal)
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
