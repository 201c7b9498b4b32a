"""Independent float64 numpy forward passes of the encoders and heads, for the tests.

Written from the equations in gtrl_jax/encoders/'s docstrings (and the reference PyTorch
code), not from the Flax code: explicit patch slicing, per-head loops, erf from `math`.
`params` are the nested dicts that `Networks.init` returns (converted to float64 here);
`cfg` is a ModelConfig, read only for its numbers.
"""
from __future__ import annotations

import math

import numpy as np

_erf = np.vectorize(math.erf)


def f64(tree):
    """Nested dict of arrays -> same dict of float64 numpy arrays."""
    if isinstance(tree, dict):
        return {k: f64(v) for k, v in tree.items()}
    return np.asarray(tree, dtype=np.float64)


def linear(p, x):
    y = x @ p["kernel"]
    return y + p["bias"] if "bias" in p else y


def layer_norm(p, x, eps):
    mu = x.mean(axis=-1, keepdims=True)
    var = ((x - mu) ** 2).mean(axis=-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def gelu(x, exact=True):
    if exact:
        return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))
    return 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x ** 3)))


def softmax(x):
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def patches(image, cfg):
    """(B, H, W, C) uint8 -> (B, rows*cols, ph*pw*C) float64 in [0, 1]; patch r*cols + c is the
    pixel block rows [r*ph, (r+1)*ph), cols [c*pw, (c+1)*pw), flattened (pixel row, col, channel)."""
    x = np.asarray(image, np.float64) / 255.0
    rows, cols = cfg.grid
    ph, pw = cfg.image_height // rows, cfg.image_width // cols
    out = []
    for r in range(rows):
        for c in range(cols):
            block = x[:, r * ph:(r + 1) * ph, c * pw:(c + 1) * pw, :]
            out.append(block.reshape(x.shape[0], -1))  # C-order: (ph, pw, C)
    return np.stack(out, axis=1)


def block(p, x, cfg):
    """x + Out(MSA(LN x)); x + MLP(LN x). Returns (x, attention (B, heads, T, T))."""
    b, t, _ = x.shape
    hd, inner = cfg.head_dim, cfg.heads * cfg.head_dim
    qkv = layer_norm(p["ln1"], x, cfg.ln_eps) @ p["qkv"]["kernel"]
    q, k, v = qkv[..., :inner], qkv[..., inner:2 * inner], qkv[..., 2 * inner:]
    attention = np.zeros((b, cfg.heads, t, t))
    mixed = np.zeros((b, t, inner))
    for n in range(b):
        for h in range(cfg.heads):
            cols = slice(h * hd, (h + 1) * hd)
            a = softmax(q[n, :, cols] @ k[n, :, cols].T / math.sqrt(hd))
            attention[n, h] = a
            mixed[n, :, cols] = a @ v[n, :, cols]
    x = x + linear(p["out"], mixed)
    hidden = gelu(linear(p["mlp_in"], layer_norm(p["ln2"], x, cfg.ln_eps)), cfg.gelu_exact)
    return x + linear(p["mlp_out"], hidden), attention


def _blocks(params, x, cfg):
    attention = []
    for i in range(cfg.blocks):
        x, a = block(params[f"block_{i}"], x, cfg)
        attention.append(a)
    return x, attention


def got(params, image, goal, cfg):
    """GoT latent (B, D) = LN(output of the goal token at index 0), and attention per block."""
    params = f64(params)
    goal = np.asarray(goal, np.float64)
    goal_token = linear(params["goal_token"], goal)[:, None, :]
    tokens = linear(params["patch_embed"], patches(image, cfg))
    x = np.concatenate([goal_token, tokens], axis=1) + params["pos_embed"][None]
    x, attention = _blocks(params, x, cfg)
    return layer_norm(params["ln_out"], x[:, 0], cfg.ln_eps), attention


def sincos(rows, cols, dim, temperature=10000.0):
    """SimpleViT's 2-D sin-cos embedding, element by element."""
    quarter = dim // 4
    pe = np.zeros((rows * cols, dim))
    for r in range(rows):
        for c in range(cols):
            for i in range(quarter):
                w = temperature ** (-i / (quarter - 1))
                n = r * cols + c
                pe[n, i] = math.sin(c * w)
                pe[n, quarter + i] = math.cos(c * w)
                pe[n, 2 * quarter + i] = math.sin(r * w)
                pe[n, 3 * quarter + i] = math.cos(r * w)
    return pe


def vit(params, image, goal, cfg):
    """ViT latent [LN(class token or mean of tokens), Linear(goal)] and attention per block."""
    params = f64(params)
    goal = np.asarray(goal, np.float64)
    x = linear(params["patch_embed"], patches(image, cfg))
    if cfg.vit_posemb == "sincos":
        x = x + sincos(*cfg.grid, cfg.dim)[None]
    if cfg.vit_pool == "cls":
        cls = np.broadcast_to(params["cls_token"], (x.shape[0], 1, cfg.dim))
        x = np.concatenate([cls, x], axis=1)
    if cfg.vit_posemb == "learned":
        x = x + params["pos_embed"][None]
    x, attention = _blocks(params, x, cfg)
    readout = x[:, 0] if cfg.vit_pool == "cls" else x.mean(axis=1)
    latent = np.concatenate([layer_norm(params["ln_out"], readout, cfg.ln_eps),
                             linear(params["goal_embed"], goal)], axis=-1)
    return latent, attention


def conv2d_valid(x, kernel, bias, stride):
    """out[b, i, j, o] = bias[o] + sum_{di, dj, c} x[b, i*s + di, j*s + dj, c] kernel[di, dj, c, o]."""
    k = kernel.shape[0]
    ho = (x.shape[1] - k) // stride + 1
    wo = (x.shape[2] - k) // stride + 1
    out = np.zeros((x.shape[0], ho, wo, kernel.shape[-1])) + bias
    for di in range(k):
        for dj in range(k):
            window = x[:, di:di + stride * (ho - 1) + 1:stride, dj:dj + stride * (wo - 1) + 1:stride, :]
            out += window @ kernel[di, dj]
    return out


def convnet(params, image, goal, cfg):
    params = f64(params)
    x = np.asarray(image, np.float64) / 255.0
    for i in range(len(cfg.conv_channels)):
        p = params[f"conv_{i}"]
        x = np.maximum(conv2d_valid(x, p["kernel"], p["bias"], cfg.conv_stride), 0.0)
    goal_embedding = linear(params["goal_embed"], np.asarray(goal, np.float64))
    return np.concatenate([x.mean(axis=(1, 2)), goal_embedding], axis=-1)


def mlp(params, x, n_hidden):
    """ReLU MLP over layers hidden_0 .. hidden_{n-1} of `params`."""
    for i in range(n_hidden):
        x = np.maximum(linear(params[f"hidden_{i}"], x), 0.0)
    return x


def actor(params, latent, cfg):
    params = f64(params)
    x = mlp(params, np.asarray(latent, np.float64), len(cfg.actor_hidden))
    log_std = np.clip(linear(params["log_std"], x), cfg.log_std_min, cfg.log_std_max)
    return linear(params["mean"], x), log_std


def critic(params, latent, action, cfg):
    params = f64(params)
    x = np.concatenate([np.asarray(latent, np.float64), np.asarray(action, np.float64)], axis=-1)
    return tuple(linear(params[q]["out"], mlp(params[q], x, len(cfg.critic_hidden)))[:, 0]
                 for q in ("q1", "q2"))
