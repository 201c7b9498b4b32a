"""numpy-only policy runtime for the robot: load a `gtrl export` file and act.

    from gtrl_jax.inference import load
    policy = load("policy.npz")
    v, omega = policy.act(image_stack, goal)       # uint8 (H, W, 3·K), float32 (2,)
    a = policy.act_normalized(image_stack, goal)   # the raw action tanh(mean) in [-1, 1]^2

Imports numpy and the standard library only (a robot copies this file, or installs the
project without extras). The forward pass is the Flax actor's (gtrl_jax/encoders.py,
gtrl_jax/networks.py) in float32, read top to bottom, with exact shortcuts (same function,
different float rounding):
- 1/255 is folded into the first layer's weights (patch embedding / first conv);
- 1/sqrt(head_dim) is folded into the query weights;
- every LayerNorm's scale and bias are folded into the layer after it (a trailing 1 column
  carries the bias), and GELU's ½ into the MLP's output weights;
- the actor reads only the goal token (index 0) of the last block, so the last block
  computes keys/values for every token but the query, attention row, output projection
  and MLP of token 0 alone (GoT and class-token ViT; mean-pool ViT needs all rows).
The erf GELU is evaluated as x·½(1 + tanh(x·P(|x|))) (|error| < 1e-6, see _GELU_ERF_P).
"""
from __future__ import annotations

import json
import math
import os
import zipfile

import numpy as np

FORMAT = "gtrl-policy"
FORMAT_VERSION = 1
META_KEY = "__meta__"

__all__ = ["load", "Policy", "FORMAT", "FORMAT_VERSION", "META_KEY", "gelu", "sincos_posemb", "command"]


# --- numerics -------------------------------------------------------------------------

# Exact (erf) GELU as x·½(1 + tanh(x·P(|x|))) with P of degree 6, a weighted minimax fit of
# atanh(erf(x/√2))/x: |error| < 1e-6 against the float64 erf GELU over all float32 inputs
# (XLA's own float32 erf GELU is 1.3e-6 off), in 17 passes over the (tokens × mlp_dim)
# activation where a rational erf needs 26 — that activation is where latency is spent.
# atanh∘erf grows like x·|x|, so a polynomial in |x| (not x²) converges fast.
_GELU_ERF_P = tuple(np.float32(c) for c in (
    7.97789182e-01, 5.09339746e-04, 3.54456585e-02, 5.26481114e-04, 8.84456989e-05,
    -2.61075588e-04, 3.40166104e-05))
# The tanh-approximate GELU (jax.nn.gelu(approximate=True)): tanh(√(2/π)(x + 0.044715 x³)).
_GELU_TANH = (np.float32(math.sqrt(2.0 / math.pi)), np.float32(0.044715 * math.sqrt(2.0 / math.pi)))


class _Scratch:
    """Float32 work arrays per activation shape, reused across calls (fresh half-megabyte
    arrays on every call cost page faults)."""

    def __init__(self, count: int, fill_last_column: float | None = None):
        self.count, self.fill, self.by_shape = count, fill_last_column, {}

    def get(self, shape):
        if shape not in self.by_shape:
            arrays = [np.empty(shape, np.float32) for _ in range(self.count)]
            if self.fill is not None:
                for a in arrays:
                    a[..., -1] = self.fill
            self.by_shape[shape] = arrays
        return self.by_shape[shape]


def _gelu_twice(x, exact: bool, scratch: _Scratch):
    """2·GELU(x) in place (the runtime folds the ½ into the next layer's weights)."""
    u, p = scratch.get(x.shape)[:2]
    if exact:
        np.abs(x, out=u)
        np.multiply(u, _GELU_ERF_P[-1], out=p)
        for c in _GELU_ERF_P[-2:0:-1]:
            p += c
            p *= u
        p += _GELU_ERF_P[0]
    else:
        np.multiply(x, x, out=p)
        p *= _GELU_TANH[1]
        p += _GELU_TANH[0]
    p *= x
    np.tanh(p, out=p)
    p += np.float32(1.0)
    x *= p
    return x


def gelu(x, exact: bool = True) -> np.ndarray:
    """GELU of float32 x (a new array): erf form if `exact`, else the tanh approximation."""
    y = np.array(x, dtype=np.float32)
    return _gelu_twice(y, exact, _Scratch(2)) * np.float32(0.5)


def _normalize(x, eps, mean_vec, out=None):
    """(x - mean) / sqrt(var + eps) over the last axis: a LayerNorm whose scale and bias are
    folded into the next layer (written into out[..., :-1] when given). The means are
    products with mean_vec = full(D, 1/D): numpy's reductions over a short last axis are slower."""
    xc = x - (x @ mean_vec)[..., None]
    std = np.sqrt((xc * xc) @ mean_vec + np.float32(eps))
    if out is None:
        return xc / std[..., None]
    np.divide(xc, std[..., None], out=out[..., :-1])
    return out


def _fold_norm(scale, bias, kernel, kernel_bias=None):
    """Weights acting on normalize(x) with a trailing 1 column: LayerNorm(x) @ kernel + b
    = [normalize(x), 1] @ [[scale ⊙ kernel], [bias @ kernel + b]] (exact algebra)."""
    b = bias @ kernel + (0.0 if kernel_bias is None else kernel_bias)
    return np.concatenate([scale[:, None] * kernel, b[None]]).astype(np.float32)


def _softmax_(x, axis):
    """Softmax along `axis`, in place."""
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
    a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    return float((a[0] + 1.0) * 0.5 * v_max), float(a[1] * omega_max)


# --- loading --------------------------------------------------------------------------

def _read(path):
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"policy file {path!r} does not exist; write one with `gtrl export`")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, OSError, ValueError) as e:
        raise ValueError(f"{path!r} is not a gtrl policy export (.npz): {e}") from None
    if META_KEY not in arrays:
        raise ValueError(f"{path!r} has no {META_KEY!r} entry: not a file written by `gtrl export`")
    try:
        meta = json.loads(arrays.pop(META_KEY).tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path!r}: unreadable {META_KEY!r} metadata ({e})") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path!r} is not a {FORMAT} file (format={meta.get('format')!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path!r} has format version {meta.get('format_version')!r}; this "
                         f"runtime reads version {FORMAT_VERSION}: re-export it with this version "
                         f"of `gtrl export` (or use the matching runtime)")
    return meta, arrays


def load(path) -> "Policy":
    """Load a policy written by `gtrl export` (ValueError if it is not one)."""
    meta, arrays = _read(path)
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
        self._scratch, self._hidden = _Scratch(2), _Scratch(1)
        self._normed = _Scratch(1, fill_last_column=1.0)  # [normalize(x), 1] inputs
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
        self.patch_w = p("encoder/patch_embed/kernel") / np.float32(255.0)
        self.patch_b = p("encoder/patch_embed/bias")
        dim = self.patch_w.shape[1]
        self._mean_vec = np.full(dim, 1.0 / dim, np.float32)  # token means as a product
        if self.kind == "got":
            self.goal_w, self.goal_b = p("encoder/goal_token/kernel"), p("encoder/goal_token/bias")
            self.pos = p("encoder/pos_embed")
        else:
            self.cls = p("encoder/cls_token") if self.pool == "cls" else None
            self.pos = (p("encoder/pos_embed") if model["vit_posemb"] == "learned" else None)
            self.sincos = (sincos_posemb(self.rows, self.cols, dim)
                           if model["vit_posemb"] == "sincos" else None)
            self.goal_w, self.goal_b = p("encoder/goal_embed/kernel"), p("encoder/goal_embed/bias")
        inner = self.heads * self.head_dim
        scale = np.float32(1.0 / math.sqrt(self.head_dim))
        self.blocks = []
        for i in range(model["blocks"]):
            b = f"encoder/block_{i}/"
            qkv = p(b + "qkv/kernel")
            qkv = np.concatenate([qkv[:, :inner] * scale, qkv[:, inner:]], axis=1)
            ln1, ln2 = (p(b + "ln1/scale"), p(b + "ln1/bias")), (p(b + "ln2/scale"), p(b + "ln2/bias"))
            self.blocks.append(dict(
                qkv_t=np.ascontiguousarray(_fold_norm(*ln1, qkv).T),  # (3·inner, D+1)
                out=(p(b + "out/kernel"), p(b + "out/bias")),
                mlp_in=_fold_norm(*ln2, p(b + "mlp_in/kernel"), p(b + "mlp_in/bias")),
                # ½ of GELU folded in: the block computes 2·GELU (_gelu_twice).
                mlp_out=(p(b + "mlp_out/kernel") * np.float32(0.5), p(b + "mlp_out/bias"))))
        self._fold_ln_out(p, dim)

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
        if not np.all(np.isfinite(goal)):
            raise ValueError(f"goal {goal} is not finite: refusing to act on it")
        return image, goal

    def _patches(self, image):
        ph, pw = self.height // self.rows, self.width // self.cols
        x = image.reshape(self.rows, ph, self.cols, pw, self.in_channels).transpose(0, 2, 1, 3, 4)
        return x.reshape(self.rows * self.cols, ph * pw * self.in_channels).astype(np.float32)

    def _block(self, x, blk, first_only: bool):
        t, (heads, hd) = x.shape[0], (self.heads, self.head_dim)
        inner = heads * hd
        n = _normalize(x, self.eps, self._mean_vec, self._normed.get((t, x.shape[1] + 1))[0])
        # Projections computed transposed, (q|k|v, head, head_dim, token): every attention
        # product below then multiplies contiguous (or transposed-contiguous) matrices and
        # the softmax reduces over a leading axis — both faster in numpy than the
        # token-major layout with its transposes.
        if first_only:  # keys/values of every token, the query of token 0 only
            q = (blk["qkv_t"][:inner] @ n[0]).reshape(heads, hd, 1)
            k, v = (blk["qkv_t"][inner:] @ n.T).reshape(2, heads, hd, t)
        else:
            q, k, v = (blk["qkv_t"] @ n.T).reshape(3, heads, hd, t)
        tq = q.shape[2]
        att = _softmax_(k.transpose(0, 2, 1) @ q, axis=1)           # (heads, keys, queries)
        mixed = (v @ att).reshape(inner, tq)                         # (heads·head_dim, queries)
        x = (x[:1] if first_only else x) + mixed.T @ blk["out"][0] + blk["out"][1]
        n = _normalize(x, self.eps, self._mean_vec, self._normed.get((tq, x.shape[1] + 1))[0])
        # The (tokens × mlp_dim) activation goes into a reused buffer: a fresh one per call
        # costs page faults comparable to the matmul itself.
        w_in = blk["mlp_in"]
        h = np.matmul(n, w_in, out=self._hidden.get((tq, w_in.shape[1]))[0])
        h = _gelu_twice(h, self.gelu_exact, self._scratch)
        return x + h @ blk["mlp_out"][0] + blk["mlp_out"][1]

    def _encode_transformer(self, image, goal):
        x = self._patches(image) @ self.patch_w + self.patch_b
        if self.kind == "got":
            x = np.concatenate([(goal @ self.goal_w + self.goal_b)[None], x]) + self.pos
        else:
            if self.sincos is not None:
                x = x + self.sincos
            if self.cls is not None:
                x = np.concatenate([self.cls[None], x])
            if self.pos is not None:
                x = x + self.pos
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
        return np.tanh(x @ self.mean_w + self.mean_b).astype(np.float32)

    def act(self, image_stack, goal) -> tuple[float, float]:
        """(v m/s, ω rad/s) for one observation."""
        return command(self.act_normalized(image_stack, goal), self.v_max, self.omega_max)
