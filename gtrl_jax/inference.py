"""numpy-only policy runtime for the robot: load a `gtrl export` file and act.

    from gtrl_jax.inference import load
    policy = load("policy.npz")
    v, omega = policy.act(image_stack, goal)       # uint8 (H, W, 3·K), float32 (2,)
    a = policy.act_normalized(image_stack, goal)   # the raw action tanh(mean) in [-1, 1]^2

Imports numpy and the standard library only (a robot copies this file, or installs the
project without extras). The forward pass is the Flax actor's (gtrl_jax/encoders.py,
gtrl_jax/networks.py) in float32, read top to bottom, with three exact shortcuts:
- 1/255 is folded into the first layer's weights (patch embedding / first conv);
- 1/sqrt(head_dim) is folded into the query weights;
- the actor reads only the goal token (index 0) of the last block, so the last block
  computes keys/values for every token but the query, attention row, output projection
  and MLP of token 0 alone (GoT and class-token ViT; mean-pool ViT needs all rows).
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

__all__ = ["load", "Policy", "FORMAT", "FORMAT_VERSION", "META_KEY", "erf", "sincos_posemb", "command"]


# --- numerics -------------------------------------------------------------------------

# Rational approximation of erf on [-4, 4] used by Eigen/XLA for float32 (|error| < 5e-7 evaluated in float32;
# erf(±4) = ±1 in float32), so the numpy GELU matches jax.nn.gelu(approximate=False).
_ERF_ALPHA = (-2.72614225801306e-10, 2.77068142495902e-08, -2.10102402082508e-06,
              -5.69250639462346e-05, -7.34990630326855e-04, -2.95459980854025e-03,
              -1.60960333262415e-02)
_ERF_BETA = (-1.45660718464996e-05, -2.13374055278905e-04, -1.68282697438203e-03,
             -7.37332916720468e-03, -1.42647390514189e-02)


def erf(x: np.ndarray) -> np.ndarray:
    """Vectorised erf (float32 accuracy) without scipy."""
    z = np.clip(np.asarray(x, np.float32), -4.0, 4.0)
    x2 = z * z
    p = np.polyval(np.float32(_ERF_ALPHA), x2).astype(np.float32)
    q = np.polyval(np.float32(_ERF_BETA), x2).astype(np.float32)
    return z * p / q


# GELU(x) = x Φ(x) = x (1/2 + erf(x/√2)/2). With z = x/√2 the rational erf(z) = z P(z²)/Q(z²)
# becomes x·P'(x²)/Q(x²/2)… folded once: P'(t) = P(t/2)/(2√2), Q'(t) = Q(t/2), so
# GELU(x) = x (1/2 + x P'(x²)/Q'(x²)) for |x| ≤ 4√2 and x·[x > 0] beyond (Φ is 0 or 1 there
# in float32). Fewer passes over the (tokens × mlp_dim) activation, where latency is spent.
_GELU_P = tuple(np.float32(a / 2.0 ** (len(_ERF_ALPHA) - 1 - i) / (2.0 * math.sqrt(2.0)))
                for i, a in enumerate(_ERF_ALPHA))
_GELU_Q = tuple(np.float32(b / 2.0 ** (len(_ERF_BETA) - 1 - i)) for i, b in enumerate(_ERF_BETA))
_GELU_CLIP = np.float32(4.0 * math.sqrt(2.0))


class _Scratch:
    """Float32 work arrays per activation shape, reused across calls (fresh half-megabyte
    arrays on every call cost page faults)."""

    def __init__(self, count: int):
        self.count, self.by_shape = count, {}

    def get(self, shape):
        if shape not in self.by_shape:
            self.by_shape[shape] = [np.empty(shape, np.float32) for _ in range(self.count)]
        return self.by_shape[shape]


def _gelu(x, exact: bool, scratch: _Scratch | None = None):
    """GELU of x (x may be overwritten); with `scratch` the exact variant allocates nothing."""
    if not exact:
        c = np.float32(math.sqrt(2.0 / math.pi))
        return 0.5 * x * (1.0 + np.tanh(c * (x + np.float32(0.044715) * x * x * x)))
    z, x2, p, q = (scratch or _Scratch(4)).get(x.shape)
    np.clip(x, -_GELU_CLIP, _GELU_CLIP, out=z)
    np.multiply(z, z, out=x2)
    for acc, coeffs in ((p, _GELU_P), (q, _GELU_Q)):
        np.multiply(x2, coeffs[0], out=acc)
        for i, c in enumerate(coeffs[1:]):
            acc += c
            if i < len(coeffs) - 2:
                acc *= x2
    p *= z
    p /= q
    p += np.float32(0.5)
    np.multiply(x, p, out=x)
    return x


def _layer_norm(x, scale, bias, eps):
    xc = x - x.mean(axis=-1, keepdims=True)
    var = (xc * xc).mean(axis=-1, keepdims=True)
    return xc / np.sqrt(var + np.float32(eps)) * scale + bias


def _softmax(x):
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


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
        self._scratch, self._hidden = _Scratch(4), _Scratch(1)
        if self.kind in ("got", "vit"):
            self._prepare_transformer(p, model)
        elif self.kind == "convnet":
            self._prepare_convnet(p, model)
        else:
            raise ValueError(f"unknown encoder {self.kind!r} in policy export")
        self.actor_hidden = [(p(f"actor/hidden_{i}/kernel"), p(f"actor/hidden_{i}/bias"))
                             for i in range(len(model["actor_hidden"]))]
        self.mean_w, self.mean_b = p("actor/mean/kernel"), p("actor/mean/bias")

    # -- preparation: fold constants once ---------------------------------------------
    def _prepare_transformer(self, p, model):
        self.heads, self.head_dim = model["heads"], model["head_dim"]
        self.pool = "goal" if self.kind == "got" else model["vit_pool"]
        self.patch_w = p("encoder/patch_embed/kernel") / np.float32(255.0)
        self.patch_b = p("encoder/patch_embed/bias")
        dim = self.patch_w.shape[1]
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
            self.blocks.append(dict(
                ln1=(p(b + "ln1/scale"), p(b + "ln1/bias")),
                wq=qkv[:, :inner] * scale, wkv=qkv[:, inner:],
                out=(p(b + "out/kernel"), p(b + "out/bias")),
                ln2=(p(b + "ln2/scale"), p(b + "ln2/bias")),
                mlp_in=(p(b + "mlp_in/kernel"), p(b + "mlp_in/bias")),
                mlp_out=(p(b + "mlp_out/kernel"), p(b + "mlp_out/bias"))))
        self.ln_out = (p("encoder/ln_out/scale"), p("encoder/ln_out/bias"))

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
        h = _layer_norm(x, *blk["ln1"], self.eps)
        t = x.shape[0]
        hq = h[:1] if first_only else h
        q = (hq @ blk["wq"]).reshape(hq.shape[0], self.heads, self.head_dim).transpose(1, 0, 2)
        kv = (h @ blk["wkv"]).reshape(t, 2, self.heads, self.head_dim).transpose(1, 2, 0, 3)
        att = _softmax(q @ kv[0].transpose(0, 2, 1))                # (heads, Tq, T)
        mixed = (att @ kv[1]).transpose(1, 0, 2).reshape(hq.shape[0], -1)
        x = (x[:1] if first_only else x) + mixed @ blk["out"][0] + blk["out"][1]
        ln2 = _layer_norm(x, *blk["ln2"], self.eps)
        # The (tokens × mlp_dim) activation goes into a reused buffer: a fresh one per call
        # costs page faults comparable to the matmul itself.
        w_in = blk["mlp_in"][0]
        h = np.matmul(ln2, w_in, out=self._hidden.get((x.shape[0], w_in.shape[1]))[0])
        h += blk["mlp_in"][1]
        h = _gelu(h, self.gelu_exact, self._scratch)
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
        readout = x.mean(axis=0) if self.pool == "mean" else x[0]
        latent = _layer_norm(readout, *self.ln_out, self.eps)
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
