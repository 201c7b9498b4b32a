"""numpy-only policy runtime for the robot: load a `gtrl export` file and act.

    from gtrl_jax.inference import load
    policy = load("policy.npz")
    v, omega = policy.act(image_stack, goal)       # uint8 (H, W, 3·K), float32 (2,)
    a = policy.act_normalized(image_stack, goal)   # the raw action tanh(mean) in [-1, 1]^2

Imports numpy and the standard library only (a robot copies this file, policy_file.py and
robot.py, or installs the project without extras). Safety: `load` refuses files whose weights
do not fit their metadata or are not finite; `act` refuses goals outside the goal state's range
(metres instead of the normalised d̂, say) and raises rather than return a non-finite or
out-of-range command, so `RobotLoop` stops the robot instead of driving it. The forward pass is the Flax actor's (gtrl_jax/encoders.py,
gtrl_jax/networks.py) in float32, read top to bottom, with exact shortcuts (the same
function up to float rounding; weights are multiplied out once, in float64, at load):
- 1/255 is folded into the first layer's weights (patch embedding / first conv);
- every LayerNorm's scale and bias are folded into the layer after it (a trailing 1 column
  of its output carries the bias);
- the residual stream is kept centred (each token's mean over D is 0: the weights writing
  into it have their mean over D removed), so a LayerNorm is x / sqrt(mean(x²) + eps);
- attention is multiplied out per head: logits n A_h nᵀ with A_h = Q_h K_hᵀ/√head_dim and
  output Σ_h softmax(·) n M_h with M_h = V_h O_h — (D+1)-wide products, no q/k/v and no
  output projection; the softmax skips its max shift when a bound computed at load shows
  every logit within ±60;
- GELU(h) = ½h + ½|h|·tanh(R(|h|)): the linear half of the MLP is one small product
  n (½ W_in W_out), the odd half runs 15 passes over the (tokens × mlp_dim) activation
  (_odd_gelu_; |error| < 1e-6 for the erf GELU, see _GELU_P);
- the actor reads only the goal token (index 0) of the last block, so the last block runs
  the attention row and MLP of token 0 alone (GoT and class-token ViT; mean-pool ViT needs
  all rows).
"""
from __future__ import annotations

import math
import os

import numpy as np

try:  # inside the package; a robot may also copy the three files side by side
    from gtrl_jax import policy_file
except ImportError:  # pragma: no cover - the copied-files layout
    import policy_file

__all__ = ["load", "Policy", "gelu", "sincos_posemb", "command", "GOAL_RANGE"]

# The goal state's range (eqs. 16–18): d̂ = min(d / λ, 1) ∈ [0, 1], Δφ̂ = Δφ / π ∈ [−1, 1].
GOAL_RANGE = ((0.0, 1.0), (-1.0, 1.0))
_GOAL_TOLERANCE = 1e-5   # float32 rounding of a value computed at the boundary


# --- numerics -------------------------------------------------------------------------

# GELU(x) = ½(x + |x|·tanh(|x|·P(|x|))), tanh being odd. Exact (erf) GELU: P of degree 6, a
# weighted minimax fit of atanh(erf(x/√2))/x, evaluated as below in float32: |error| < 1e-6
# against the float64 erf GELU (tests/test_export.py); atanh∘erf grows like x·|x|, so a
# polynomial in |x| (not x²) converges fast. tanh GELU (jax.nn.gelu(approximate=True)):
# P(u) = √(2/π)(1 + 0.044715 u²). Coefficients from the constant term up.
_GELU_P = {
    True: (7.977850322e-01, 5.285837335e-04, 3.541264583e-02, 5.538990444e-04,
           7.663658122e-05, -2.585458901e-04, 3.380419703e-05),
    False: (math.sqrt(2.0 / math.pi), 0.0, 0.044715 * math.sqrt(2.0 / math.pi)),
}


def _gelu_odd_part(exact: bool):
    """(α, r) with |x|·tanh(|x|·P(|x|)) = (1/α)·|y|·tanh(R(|y|)) for y = αx, where
    R(u) = u^(m+1) + r[0]·u^m + … + r[-1]·u is monic: α = c_m^(1/(m+1)) scales the input
    (folded into the layer before), so Horner's first step is an add, not a multiply."""
    c = _GELU_P[exact]
    m = len(c) - 1
    alpha = c[m] ** (1.0 / (m + 1))
    r = tuple(np.float32(c[k] / alpha ** (k + 1)) for k in range(m - 1, -1, -1))
    return alpha, r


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
    alpha, r = _gelu_odd_part(exact)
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


def _fold_norm(scale, bias, kernel, kernel_bias=None):
    """Weights acting on normalize(x) with a trailing 1 column: LayerNorm(x) @ kernel + b
    = [normalize(x), 1] @ [[scale ⊙ kernel], [bias @ kernel + b]] (exact algebra)."""
    scale, bias, kernel = (np.asarray(a, np.float64) for a in (scale, bias, kernel))
    b = bias @ kernel + (0.0 if kernel_bias is None else np.asarray(kernel_bias, np.float64))
    return np.concatenate([scale[:, None] * kernel, b[None]])  # float64: callers fold on


def _centre(w, axis=-1):
    """w minus its mean over `axis` (the D outputs of a layer writing into the residual
    stream), computed in float64, stored float32."""
    w = np.asarray(w, np.float64)
    return np.ascontiguousarray(w - w.mean(axis=axis, keepdims=True), np.float32)


def _softmax_(x, axis, shift: bool = True):
    """Softmax along `axis`, in place; `shift=False` skips subtracting the max, for logits
    known to lie in [-60, 60] (exp neither overflows nor leaves the normal range)."""
    if shift:
        x -= x.max(axis=axis, keepdims=True)
    np.exp(x, out=x)
    x /= x.sum(axis=axis, keepdims=True)
    return x


def sincos_posemb(rows: int, cols: int, dim: int, temperature: float = 10000.0) -> np.ndarray:
    """SimpleViT's fixed 2-D position embedding (rows*cols, dim) — same as the Flax ViT's."""
    y, x = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    quarter = dim // 4
    omega = 1.0 / temperature ** (np.arange(quarter) / (quarter - 1))
    y = y.reshape(-1)[:, None] * omega[None, :]
    x = x.reshape(-1)[:, None] * omega[None, :]
    return np.concatenate([np.sin(x), np.cos(x), np.sin(y), np.cos(y)], axis=1).astype(np.float32)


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
    """Load a policy written by `gtrl export`. Raises `policy_file.PolicyFileError` (a
    ValueError) if it is not one, if any weight's shape disagrees with its metadata, or if
    any weight is NaN/inf."""
    meta, arrays = policy_file.read(path)
    policy_file.validate(meta, arrays, repr(os.fspath(path)))
    return Policy(meta, arrays)


class _Params:
    """Read '/'-joined names with a clear error when an export lacks an array."""

    def __init__(self, arrays):
        self.arrays = arrays

    def __call__(self, name):
        if name not in self.arrays:
            raise ValueError(f"policy export is missing parameter {name!r}")
        return self.arrays[name].astype(np.float32)


class Policy:
    """Deterministic actor: tanh(mean(obs)) and the env's (v, ω) mapping.

    Reuses work buffers between calls (for speed), so one Policy serves one thread."""

    def __init__(self, meta: dict, arrays: dict):
        self.meta = meta
        model = meta["model"]
        self.kind = model["encoder"]
        self.height, self.width = meta["image_height"], meta["image_width"]
        self.in_channels = meta["channels"] * meta["frames"]
        self.rows, self.cols = model["grid"]
        self.eps = float(model["ln_eps"])
        self.gelu_exact = bool(model["gelu_exact"])
        self.v_max, self.omega_max = float(meta["v_max"]), float(meta["omega_max"])
        p = _Params(arrays)
        self._gelu_alpha, self._gelu_r = _gelu_odd_part(self.gelu_exact)
        self._normed = _OnesColumn()
        self.actor_hidden = [(p(f"actor/hidden_{i}/kernel"), p(f"actor/hidden_{i}/bias"))
                             for i in range(len(model["actor_hidden"]))]
        if self.kind in ("got", "vit"):
            self._prepare_transformer(p, model)
        elif self.kind == "convnet":
            self._prepare_convnet(p, model)
        else:
            raise ValueError(f"unknown encoder {self.kind!r} in policy export")
        self.mean_w, self.mean_b = p("actor/mean/kernel"), p("actor/mean/bias")

    # -- preparation: fold constants once ---------------------------------------------
    def _prepare_transformer(self, p, model):
        self.heads, self.head_dim = model["heads"], model["head_dim"]
        self.pool = "goal" if self.kind == "got" else model["vit_pool"]
        # The residual stream is kept centred (every token's mean over D is 0): LayerNorm
        # ignores a token's mean, so every weight that writes into the stream has its mean
        # over the D outputs removed (_centre) and the LayerNorms skip their centring.
        self.patch_w = _centre(p("encoder/patch_embed/kernel") / 255.0)
        dim = self.patch_w.shape[1]
        self._mean_vec = np.full(dim, 1.0 / dim, np.float32)  # token means as a product
        # Every additive term of the input tokens in one array (`add`): row 0 the goal token's
        # bias (GoT) or the class token (ViT), the patch rows the embedding bias (+ sin-cos),
        # then the learned position embedding over all rows.
        patches = self.rows * self.cols
        add = np.tile(p("encoder/patch_embed/bias"), (patches, 1))
        if self.kind == "got":
            self.goal_w = _centre(p("encoder/goal_token/kernel"))
            first, pos = p("encoder/goal_token/bias"), p("encoder/pos_embed")
        else:  # the ViT's goal embedding joins the latent, not the token stream
            self.goal_w, self.goal_b = p("encoder/goal_embed/kernel"), p("encoder/goal_embed/bias")
            first = p("encoder/cls_token") if self.pool == "cls" else None
            pos = p("encoder/pos_embed") if model["vit_posemb"] == "learned" else None
            if model["vit_posemb"] == "sincos":
                add += sincos_posemb(self.rows, self.cols, dim)
        self._prefix = int(first is not None)
        if first is not None:
            add = np.concatenate([first[None], add])
        if pos is not None:
            add += pos
        self.blocks = [self._prepare_block(p, f"encoder/block_{i}/", dim)
                       for i in range(model["blocks"])]
        self._fold_ln_out(p, dim)
        self._token_add = _centre(add)
        self._tokens = np.zeros((self._prefix + patches, dim), np.float32)
        # One work array, reused by every call (fresh half-megabyte arrays per call cost page
        # faults), holds first the float32 patches, then the MLP activation and its GELU work
        # array: sharing it keeps the per-call working set (and cache misses) smaller.
        hidden = 2 * self._tokens.shape[0] * self.blocks[0]["mlp_in"].shape[1]
        self._work = np.empty(max(hidden, self.patch_w.size // dim * patches), np.float32)

    def _prepare_block(self, p, b, dim):
        """One block's weights, multiplied out in float64 (exact algebra, float32 storage).

        Attention: with n = [normalize(x), 1] and per head h the folded query/key/value
        weights Q_h, K_h, V_h ((D+1) × head_dim) and output rows O_h (head_dim × D), the
        logits are n A_h nᵀ with A_h = Q_h K_hᵀ / √head_dim and the output is
        Σ_h softmax(…) n M_h with M_h = V_h O_h: (D+1)-wide products in place of
        head_dim-wide ones (D + 1 < head_dim in the default model) and no output projection.
        MLP: GELU(h) = ½(h + |h|·tanh(…)), so GELU(h) O + b = n (½ W O) + odd(αh) O/(2α) + b:
        the linear half is one small product, the scale α of _gelu_odd_part rides on W."""
        heads, hd = self.heads, self.head_dim
        inner = heads * hd
        f64 = lambda name: p(name).astype(np.float64)  # noqa: E731
        qkv = _fold_norm(p(b + "ln1/scale"), p(b + "ln1/bias"), p(b + "qkv/kernel"))
        q, k, v = (qkv[:, j * inner:(j + 1) * inner].reshape(dim + 1, heads, hd) for j in range(3))
        out_w = f64(b + "out/kernel").reshape(heads, hd, dim)
        logits = np.einsum("ihc,jhc->hij", q, k) / math.sqrt(hd)   # A_h[i, j] at [h, i, j]
        values = np.einsum("ihc,hcd->ihd", v, out_w)                # M_h[i, d] at [i, h, d]
        w_in = _fold_norm(p(b + "ln2/scale"), p(b + "ln2/bias"), p(b + "mlp_in/kernel"),
                          p(b + "mlp_in/bias"))
        w_out = f64(b + "mlp_out/kernel")
        # Biases ride on n's ones column: the output bias split over the heads (each head's
        # attention weights sum to 1), the MLP's output bias on its linear half.
        values[dim] += f64(b + "out/bias") / heads
        linear = 0.5 * w_in @ w_out
        linear[dim] += f64(b + "mlp_out/bias")
        # |logit| = |n A_h nᵀ| ≤ ‖n‖² ‖A_h‖₂ ≤ (D + 1) ‖A_h‖₂: the softmax may skip its max
        # shift when that bound is safe for exp in float32 (decided once per model).
        bound = (dim + 1) * max(np.linalg.norm(a, 2) for a in logits)
        alpha = self._gelu_alpha
        f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
        return dict(
            # n @ keys = [n A_hᵀ] at (token, head, ·); query_row: n_0 @ query_row = [n_0 A_h]
            keys=f32(logits.transpose(2, 0, 1).reshape(dim + 1, heads * (dim + 1))),
            query_row=f32(logits.transpose(1, 0, 2).reshape(dim + 1, heads * (dim + 1))),
            values=_centre(values).reshape(dim + 1, heads * dim),   # n @ values = [n M_h]
            softmax_shift=bool(bound > 60.0),
            mlp_in=f32(w_in * alpha),
            mlp_linear=_centre(linear),
            mlp_out=_centre(w_out / (2.0 * alpha)))

    def _fold_ln_out(self, p, dim):
        """ln_out's scale/bias into the actor's first layer (its first `dim` input rows)."""
        scale, bias = p("encoder/ln_out/scale"), p("encoder/ln_out/bias")
        w, b = self.actor_hidden[0]
        w_img = w[:dim]
        self.actor_hidden[0] = (np.concatenate([scale[:, None] * w_img, w[dim:]]).astype(np.float32),
                                (b + bias @ w_img).astype(np.float32))

    def _prepare_convnet(self, p, model):
        self.conv_stride, k = model["conv_stride"], model["conv_kernel"]
        self.convs = []
        for i in range(len(model["conv_channels"])):
            w = p(f"encoder/conv_{i}/kernel")  # (k, k, in, out)
            if i == 0:
                w = w / np.float32(255.0)
            self.convs.append((w.reshape(k * k * w.shape[2], w.shape[3]), p(f"encoder/conv_{i}/bias"), k))
        self.goal_w, self.goal_b = p("encoder/goal_embed/kernel"), p("encoder/goal_embed/bias")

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
                                 f"goal_state(pose, goal_xy) (gtrl_jax.robot), not metres "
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
        np.matmul(self._patches(image), self.patch_w, out=tokens[self._prefix:])
        if self.kind == "got":
            np.matmul(goal, self.goal_w, out=tokens[0])
        x = tokens + self._token_add
        last = len(self.blocks) - 1
        for i, blk in enumerate(self.blocks):
            x = self._block(x, blk, first_only=(i == last and self.pool != "mean"))
        latent = _normalize(x.mean(axis=0) if self.pool == "mean" else x[0], self.eps,
                            self._mean_vec)
        if self.kind == "vit":
            latent = np.concatenate([latent, goal @ self.goal_w + self.goal_b])
        return latent

    def _encode_convnet(self, image, goal):
        x = image.astype(np.float32)
        s = self.conv_stride
        for w, b, k in self.convs:
            h, wd, c = x.shape
            oh, ow = (h - k) // s + 1, (wd - k) // s + 1
            st = x.strides
            cols = np.lib.stride_tricks.as_strided(
                x, (oh, ow, k, k, c), (st[0] * s, st[1] * s, st[0], st[1], st[2]), writeable=False)
            x = np.maximum(cols.reshape(oh * ow, k * k * c) @ w + b, 0.0).reshape(oh, ow, -1)
        return np.concatenate([x.mean(axis=(0, 1)), goal @ self.goal_w + self.goal_b])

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
