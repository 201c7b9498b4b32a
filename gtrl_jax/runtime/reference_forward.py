"""The exported actor's forward pass written plainly, in numpy, to be read in one sitting.

    from gtrl_jax.runtime.reference_forward import act_normalized
    meta, params = read("policy.npz")                 # the same file the fast runtime loads
    a = act_normalized(meta, params, image_stack, goal)   # tanh(mean) in [-1, 1]^2

This is the function that gtrl_jax/runtime/inference.py computes fast (after weight_folding.py's
rewrites), and that the Flax modules (gtrl_jax/encoders/, networks.py) train. It follows
the paper: patches x_p of the stacked image (8×8 grid, row-major), the goal token
t_0 = W_g g + b_g, tokens z_0 = [t_0; E x_p] + pos, L pre-norm blocks
    z' = z + MSA(LN(z)),   z = z' + MLP(LN(z')),   MLP(u) = W_2 GELU(W_1 u + b_1) + b_2,
    GELU(u) = u Φ(u) = ½ u (1 + erf(u / √2)),
and the latent h = LN(z_L[0]) that the actor's ReLU MLP maps to (mean, log σ); the
deterministic action is tanh(mean). ViT: a class token (or mean pooling) instead of the goal
token and the goal embedded beside the latent; ConvNet: ReLU convolutions, global average
pooling, the goal embedded beside. float64 throughout, no shortcut: slow, and that is fine.
numpy + standard library only.

It covers the built-in encoders (LATENTS) and uses none of their code: it is written from the
equations, one file to read in one sitting, so that the fast pass is checked against code it
does not share. An encoder added through the registry (gtrl_jax/encoders) runs in the fast
runtime without an entry here.
"""
from __future__ import annotations

import math

import numpy as np

from gtrl_jax.encoders.vit import sincos_posemb
from gtrl_jax.runtime import policy_file

_erf = np.vectorize(math.erf)


def read(path):
    """(meta, {name: float64 array}) of a policy file, checked as the runtime checks it."""
    meta, arrays = policy_file.read(path)
    policy_file.validate(meta, arrays, repr(str(path)))
    return meta, {k: v.astype(np.float64) for k, v in arrays.items()}


def linear(p, name, x):
    bias = p.get(f"{name}/bias", 0.0)
    return x @ p[f"{name}/kernel"] + bias


def layer_norm(p, name, x, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * p[f"{name}/scale"] + p[f"{name}/bias"]


def gelu(x, exact=True):
    if exact:
        return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))
    return 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x ** 3)))


def softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def attention(p, name, x, heads, head_dim):
    """Multi-head self-attention of tokens x (T, D): softmax(q kᵀ / √d) v per head."""
    q, k, v = np.split(linear(p, f"{name}/qkv", x), 3, axis=-1)
    out = []
    for h in range(heads):
        cols = slice(h * head_dim, (h + 1) * head_dim)
        weights = softmax(q[:, cols] @ k[:, cols].T / math.sqrt(head_dim))
        out.append(weights @ v[:, cols])
    return linear(p, f"{name}/out", np.concatenate(out, axis=-1))


def block(p, name, x, m):
    x = x + attention(p, name, layer_norm(p, f"{name}/ln1", x, m["ln_eps"]), m["heads"],
                      m["head_dim"])
    hidden = gelu(linear(p, f"{name}/mlp_in", layer_norm(p, f"{name}/ln2", x, m["ln_eps"])),
                  m["gelu_exact"])
    return x + linear(p, f"{name}/mlp_out", hidden)


def patches(image, rows, cols):
    """(rows·cols, ph·pw·C) patches of an (H, W, C) image in [0, 1], row-major, each flattened
    as (pixel row, pixel column, channel)."""
    h, w, c = image.shape
    ph, pw = h // rows, w // cols
    x = image.reshape(rows, ph, cols, pw, c).transpose(0, 2, 1, 3, 4)
    return x.reshape(rows * cols, ph * pw * c) / 255.0


def transformer(p, m, x):
    """The token sequence x (T, D), position embedding added when learned, through the blocks."""
    if "encoder/pos_embed" in p:
        x = x + p["encoder/pos_embed"]
    for i in range(m["blocks"]):
        x = block(p, f"encoder/block_{i}", x, m)
    return x


def got_latent(p, m, image, goal):
    """GoT: the goal token t_0 = W_g g + b_g before the patches; LN(t_0 after the blocks)."""
    x = linear(p, "encoder/patch_embed", patches(image, *m["grid"]))
    x = transformer(p, m, np.concatenate([linear(p, "encoder/goal_token", goal)[None], x]))
    return layer_norm(p, "encoder/ln_out", x[0], m["ln_eps"])


def vit_latent(p, m, image, goal):
    """ViT: [LN(class token, or the mean of the tokens, after the blocks), W goal]."""
    rows, cols = m["grid"]
    x = linear(p, "encoder/patch_embed", patches(image, rows, cols))
    if m["vit_posemb"] == "sincos":
        x = x + sincos_posemb(rows, cols, m["dim"])
    if m["vit_pool"] == "cls":
        x = np.concatenate([p["encoder/cls_token"][None], x])
    x = transformer(p, m, x)
    readout = x.mean(0) if m["vit_pool"] == "mean" else x[0]
    return np.concatenate([layer_norm(p, "encoder/ln_out", readout, m["ln_eps"]),
                           linear(p, "encoder/goal_embed", goal)])


def convnet_latent(p, m, image, goal):
    """[global average of the last ReLU conv map, W goal]; convolutions unpadded ('VALID')."""
    x, k, s = image / 255.0, m["conv_kernel"], m["conv_stride"]
    for i in range(len(m["conv_channels"])):
        oh, ow = (x.shape[0] - k) // s + 1, (x.shape[1] - k) // s + 1
        kernel = p[f"encoder/conv_{i}/kernel"]                     # (k, k, in, out)
        out = np.empty((oh, ow, kernel.shape[-1]))
        for r in range(oh):
            for c in range(ow):
                window = x[r * s:r * s + k, c * s:c * s + k]       # (k, k, in)
                out[r, c] = np.tensordot(window, kernel, axes=3)
        x = np.maximum(out + p[f"encoder/conv_{i}/bias"], 0.0)
    return np.concatenate([x.mean(axis=(0, 1)), linear(p, "encoder/goal_embed", goal)])


LATENTS = {"got": got_latent, "vit": vit_latent, "convnet": convnet_latent}


def act_normalized(meta, p, image_stack, goal) -> np.ndarray:
    """tanh(mean) of the actor for one uint8 (H, W, C·K) image stack and goal (d̂, Δφ̂)."""
    m = policy_file.model_fields(meta)
    if m["encoder"] not in LATENTS:
        raise ValueError(f"the plain forward pass covers the encoders {sorted(LATENTS)}, not "
                         f"{m['encoder']!r} (the fast runtime, inference.load, runs every "
                         f"registered encoder)")
    x = LATENTS[m["encoder"]](p, m, np.asarray(image_stack, np.float64), np.asarray(goal, np.float64))
    for i in range(len(m["actor_hidden"])):
        x = np.maximum(linear(p, f"actor/hidden_{i}", x), 0.0)
    return np.tanh(linear(p, "actor/mean", x))
