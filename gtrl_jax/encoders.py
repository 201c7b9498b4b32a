"""Image + goal encoders in Flax: GoT (the paper's), a class-token ViT and the reference ConvNet.

Every encoder takes the env's observation dict
    {"image": uint8 (B, H, W, C*K), newest frame in the last C channels,
     "goal":  float32 (B, goal_dim)}
and returns a latent (B, L). Pixels stay uint8 until here; the encoder divides by 255.

Patch order (the numpy robot runtime must replicate it exactly): the image is cut into
`grid = (rows, cols)` patches of (ph, pw) = (H // rows, W // cols) pixels, patches numbered
row-major (patch r*cols + c covers rows r*ph.., cols c*pw..), each patch flattened in
(ph, pw, C*K) order (pixel row, pixel column, channel): the reference code's einops
'b c (h p1) (w p2) -> b (h w) (p1 p2 c)'.

Transformer (GoT and ViT): tokens x_0 = [t_0; E p_1; ...; E p_P] + pos, then per block
    x = x + Out(MSA(LN1 x)),  x = x + W2 GELU(W1 LN2 x)
with MSA: [q | k | v] = x Wqkv (no bias; q, k, v each heads*head_dim wide, head h uses columns
h*head_dim:(h+1)*head_dim of each), A_h = softmax(q_h k_h^T / sqrt(head_dim)) over keys,
out = concat_h(A_h v_h) Wout + b. GoT: t_0 = Linear(goal) (the goal token), latent = LN(x_0).
ViT: t_0 = learned class token (or no extra token with mean pooling); latent = [LN(readout),
Linear(goal)]. `apply(..., return_attention=True)` gives (latent, attention), attention a
tuple with one (B, heads, T, T) array per block from the same forward pass.

Attention perturbation (the paper's study; gtrl_jax/attention_perturbation.py): GoT and ViT
take an optional `perturbation` field; each selected block replaces A by perturbation(A) before
A multiplies v, and `return_attention=True` then returns the attention AFTER perturbation
(what the block really used; compare with an unperturbed model's to see where the rule fired).
With perturbation=None (the default) the traced program is exactly the unperturbed one: the
choice is made in Python at trace time and adds no operation.

Init as the reference PyTorch code: Xavier-uniform Linear weights, PyTorch-default biases
U(±1/sqrt(fan_in)), PyTorch-default Conv2d weights/biases U(±1/sqrt(fan_in)), position
embeddings and class token N(0, 1), LayerNorm scale 1 / bias 0.
"""
from __future__ import annotations

import math
from collections.abc import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from gtrl_common.errors import GTRLError
from gtrl_jax.attention_perturbation import AttentionPerturbation
from gtrl_jax.runtime.weight_folding import sincos_posemb  # numpy; shared with the robot runtime
from gtrl_jax.model_config import ModelConfig

__all__ = ["ModelConfig", "GoT", "ViT", "ConvNet", "make_encoder", "check_observation",
           "patchify", "sincos_posemb", "dummy_observation"]


def _torch_uniform(key, shape, fan_in, dtype=jnp.float32):
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)): PyTorch's default Linear bias and Conv2d init."""
    bound = 1.0 / math.sqrt(fan_in)
    return jax.random.uniform(key, shape, dtype, -bound, bound)


class Linear(nn.Module):
    """y = x W + b with the reference init (Xavier-uniform W, PyTorch-default b). Parameters
    are float32; with `dtype` bfloat16 the product runs on bfloat16 inputs (the GPU's tensor
    cores accumulate in float32) and y is bfloat16."""
    features: int
    use_bias: bool = True
    dtype: jnp.dtype | None = None

    @nn.compact
    def __call__(self, x):
        fan_in = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.xavier_uniform(), (fan_in, self.features))
        if self.dtype is not None:
            x, kernel = x.astype(self.dtype), kernel.astype(self.dtype)
        y = jnp.dot(x, kernel)
        if self.use_bias:
            bias = self.param("bias", _torch_uniform, (self.features,), fan_in)
            y = y + (bias if self.dtype is None else bias.astype(self.dtype))
        return y


def compute_dtype(cfg: ModelConfig):
    """None (float32 throughout, the paper's) or jnp.bfloat16 for ModelConfig.dtype."""
    return None if cfg.dtype == "float32" else jnp.bfloat16


def _as(x, dtype, compute):
    """x cast to dtype in mixed precision; untouched (no op in the program) in float32."""
    return x if compute is None else x.astype(dtype)


class Conv(nn.Module):
    """Unpadded ('VALID') square conv, NHWC, kernel (k, k, in, out), PyTorch-default init."""
    features: int
    kernel_size: int
    stride: int

    @nn.compact
    def __call__(self, x):
        k, c_in = self.kernel_size, x.shape[-1]
        fan_in = c_in * k * k
        kernel = self.param("kernel", _torch_uniform, (k, k, c_in, self.features), fan_in)
        bias = self.param("bias", _torch_uniform, (self.features,), fan_in)
        return conv_valid(x, kernel, self.stride) + bias


def conv_valid(x, kernel, stride: int):
    """'VALID' NHWC x HWIO convolution as k*k strided slices and one matrix product (im2col):
    the same sums as lax.conv_general_dilated, ~2x faster forward and backward on XLA:CPU for
    the small channel counts here (its weight gradient is a plain matmul, not a dilated
    convolution)."""
    k, c_in, c_out = kernel.shape[0], x.shape[-1], kernel.shape[-1]
    oh, ow = (x.shape[1] - k) // stride + 1, (x.shape[2] - k) // stride + 1
    cols = [x[:, i:i + stride * (oh - 1) + 1:stride, j:j + stride * (ow - 1) + 1:stride]
            for i in range(k) for j in range(k)]          # (B, oh, ow, C) each, HWI order
    return jnp.concatenate(cols, axis=-1) @ kernel.reshape(k * k * c_in, c_out)


def check_observation(obs, cfg: ModelConfig, image_shape: tuple[int, int, int]):
    """Validate an observation dict against the config and the networks' image shape
    (H, W, C·K); return (image uint8, goal float32).

    Runs at trace time (shapes and dtypes are static), so it costs nothing under jit."""
    if not isinstance(obs, Mapping) or "image" not in obs or "goal" not in obs:
        raise GTRLError("observation must be a dict with 'image' (uint8 (B, H, W, C*K)) and "
                        f"'goal' (float (B, {cfg.goal_dim})), got {type(obs).__name__}"
                        + (f" with keys {sorted(obs)}" if isinstance(obs, Mapping) else ""))
    image, goal = obs["image"], obs["goal"]
    want = tuple(image_shape)
    if jnp.dtype(image.dtype) != jnp.uint8:
        raise GTRLError(f"observation image must be uint8 raw pixels (the encoder divides by "
                        f"255), got dtype {image.dtype}; do not normalise it beforehand")
    if image.ndim != 4 or tuple(image.shape[1:]) != want:
        raise GTRLError(f"observation image must have shape (B, {want[0]}, {want[1]}, {want[2]}) "
                        f"= (batch, H, W, channels*frames), got {tuple(image.shape)}; add a batch "
                        f"axis, or build the networks for this image shape")
    if not jnp.issubdtype(goal.dtype, jnp.floating):
        raise GTRLError(f"observation goal must be floating point, got dtype {goal.dtype}")
    if goal.ndim != 2 or goal.shape != (image.shape[0], cfg.goal_dim):
        raise GTRLError(f"observation goal must have shape (B, {cfg.goal_dim}) with the image's "
                        f"batch B={image.shape[0]}, got {tuple(goal.shape)}")
    return image, goal.astype(jnp.float32)


def dummy_observation(cfg: ModelConfig, image_shape: tuple[int, int, int], batch: int = 1) -> dict:
    """Zero observation of images (H, W, C·K) = image_shape (for init and shape inference)."""
    return {"image": jnp.zeros((batch, *image_shape), jnp.uint8),
            "goal": jnp.zeros((batch, cfg.goal_dim), jnp.float32)}


def patchify(image, grid: tuple[int, int]):
    """uint8 (B, H, W, C) -> float32 (B, rows*cols, ph*pw*C) in [0, 1], row-major patches."""
    b, h, w, c = image.shape
    rows, cols = grid
    ph, pw = h // rows, w // cols
    x = image.astype(jnp.float32) / 255.0
    x = x.reshape(b, rows, ph, cols, pw, c)
    x = x.transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, rows * cols, ph * pw * c)


def _layer_norm(cfg: ModelConfig, name: str):
    # use_fast_variance=False: E[(x-mu)^2] as PyTorch, not E[x^2]-mu^2 (cancellation).
    return nn.LayerNorm(epsilon=cfg.ln_eps, use_fast_variance=False, name=name)


class Block(nn.Module):
    """Pre-norm transformer block; returns (tokens, attention (B, heads, T, T)).

    With `perturbation`, the softmax output is perturbed before it mixes v, and the returned
    attention is the perturbed one."""
    cfg: ModelConfig
    perturbation: AttentionPerturbation | None = None

    @nn.compact
    def __call__(self, x, readout_only: bool = False):
        cfg = self.cfg
        dt = compute_dtype(cfg)      # bfloat16: the products and the MLP activation; the
        b, t, _ = x.shape            # residual stream, LayerNorms and softmax stay float32
        inner = cfg.heads * cfg.head_dim
        qkv = Linear(3 * inner, use_bias=False, name="qkv", dtype=dt)(_layer_norm(cfg, "ln1")(x))
        q, k, v = (a.reshape(b, t, cfg.heads, cfg.head_dim) for a in jnp.split(qkv, 3, axis=-1))
        if readout_only:
            # Only token 0 (GoT's goal token, ViT's class token) reaches the latent after the
            # last block, and each attention row and each token's MLP depends on its own
            # query alone: the other rows are exactly dropped (half the encoder's work at
            # 2 blocks), keys and values still come from every token.
            q, x, t = q[:, :1], x[:, :1], 1
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(cfg.head_dim)
        attention = jax.nn.softmax(_as(logits, jnp.float32, dt), axis=-1)
        if self.perturbation is not None:       # Python-level: None adds no op to the program
            attention = self.perturbation(attention, jnp)
        mixed = jnp.einsum("bhqk,bkhd->bqhd", _as(attention, dt, dt), v).reshape(b, t, inner)
        x = x + _as(Linear(cfg.dim, name="out", dtype=dt)(mixed), jnp.float32, dt)
        h = Linear(cfg.mlp_dim, name="mlp_in", dtype=dt)(_layer_norm(cfg, "ln2")(x))
        h = nn.gelu(h, approximate=not cfg.gelu_exact)
        x = x + _as(Linear(cfg.dim, name="mlp_out", dtype=dt)(h), jnp.float32, dt)
        return x, attention


def _run_blocks(cfg: ModelConfig, x, perturbation: AttentionPerturbation | None = None,
                readout_only: bool = False):
    """All blocks in order; `perturbation` goes to the blocks it selects, None to the others.
    `readout_only`: the last block computes token 0 alone (its returned tokens (B, 1, D) and
    attention (B, heads, 1, T)); for a latent read from token 0 only."""
    attention = []
    for i in range(cfg.blocks):
        rule = perturbation if perturbation is not None and perturbation.applies_to(i) else None
        x, a = Block(cfg, rule, name=f"block_{i}")(x, readout_only and i == cfg.blocks - 1)
        attention.append(a)
    return x, tuple(attention)


class GoT(nn.Module):
    """Goal-guided Transformer: the goal token at index 0 attends over the image patches.

    `perturbation`: optional attention perturbation (module docstring)."""
    cfg: ModelConfig
    image_shape: tuple[int, int, int]
    perturbation: AttentionPerturbation | None = None

    @nn.compact
    def __call__(self, obs, return_attention: bool = False):
        cfg = self.cfg
        image, goal = check_observation(obs, cfg, self.image_shape)
        if self.perturbation is not None:           # trace time; make_encoder checks too
            self.perturbation.check_model(cfg, "got")
        goal_token = Linear(cfg.dim, name="goal_token")(goal)[:, None, :]
        dt = compute_dtype(cfg)
        patches = _as(Linear(cfg.dim, name="patch_embed", dtype=dt)(patchify(image, cfg.grid)),
                      jnp.float32, dt)
        pos = self.param("pos_embed", nn.initializers.normal(1.0), (cfg.tokens("got"), cfg.dim))
        x = jnp.concatenate([goal_token, patches], axis=1) + pos
        x, attention = _run_blocks(cfg, x, self.perturbation, readout_only=not return_attention)
        latent = _layer_norm(cfg, "ln_out")(x[:, 0])
        return (latent, attention) if return_attention else latent


class ViT(nn.Module):
    """Goal-conditional ViT baseline: class token (or mean pool) readout, goal concatenated after.

    `perturbation`: optional attention perturbation (module docstring)."""
    cfg: ModelConfig
    image_shape: tuple[int, int, int]
    perturbation: AttentionPerturbation | None = None

    @nn.compact
    def __call__(self, obs, return_attention: bool = False):
        cfg = self.cfg
        image, goal = check_observation(obs, cfg, self.image_shape)
        if self.perturbation is not None:           # trace time; make_encoder checks too
            self.perturbation.check_model(cfg, "vit")
        dt = compute_dtype(cfg)
        x = _as(Linear(cfg.dim, name="patch_embed", dtype=dt)(patchify(image, cfg.grid)),
                jnp.float32, dt)
        if cfg.vit_posemb == "sincos":
            x = x + jnp.asarray(sincos_posemb(*cfg.grid, cfg.dim))
        if cfg.vit_pool == "cls":
            cls = self.param("cls_token", nn.initializers.normal(1.0), (cfg.dim,))
            x = jnp.concatenate([jnp.broadcast_to(cls, (x.shape[0], 1, cfg.dim)), x], axis=1)
        if cfg.vit_posemb == "learned":
            x = x + self.param("pos_embed", nn.initializers.normal(1.0),
                               (cfg.tokens("vit"), cfg.dim))
        x, attention = _run_blocks(cfg, x, self.perturbation,
                                   readout_only=cfg.vit_pool == "cls" and not return_attention)
        readout = x[:, 0] if cfg.vit_pool == "cls" else x.mean(axis=1)
        features = _layer_norm(cfg, "ln_out")(readout)
        latent = jnp.concatenate([features, Linear(cfg.goal_embed_dim, name="goal_embed")(goal)],
                                 axis=-1)
        return (latent, attention) if return_attention else latent


class ConvNet(nn.Module):
    """The reference CNN: conv(k, s) + ReLU per layer, global average pool, goal concatenated."""
    cfg: ModelConfig
    image_shape: tuple[int, int, int]

    @nn.compact
    def __call__(self, obs, return_attention: bool = False):
        cfg = self.cfg
        if return_attention:
            raise GTRLError("the convnet encoder has no attention; use encoder 'got' or 'vit'")
        image, goal = check_observation(obs, cfg, self.image_shape)
        x = image.astype(jnp.float32) / 255.0
        for i, features in enumerate(cfg.conv_channels):
            x = nn.relu(Conv(features, cfg.conv_kernel, cfg.conv_stride, name=f"conv_{i}")(x))
        features = x.mean(axis=(1, 2))
        return jnp.concatenate([features, Linear(cfg.goal_embed_dim, name="goal_embed")(goal)],
                               axis=-1)


_ENCODERS = {"got": GoT, "vit": ViT, "convnet": ConvNet}


def make_encoder(cfg: ModelConfig, image_shape: tuple[int, int, int],
                 kind: str | None = None,
                 perturbation: AttentionPerturbation | None = None) -> nn.Module:
    """The Flax encoder of `kind` (default: cfg.encoder) for images of (H, W, C·K);
    `.apply({'params': p}, obs)`. `perturbation` (GoT / ViT only; GTRLError for the ConvNet
    or blocks the model lacks) perturbs its attention; parameters are the same either way."""
    kind = cfg.encoder if kind is None else kind
    image_shape = tuple(int(v) for v in image_shape)
    cfg.check_encoder(kind, image_shape)
    if perturbation is None:
        return _ENCODERS[kind](cfg, image_shape)
    if not isinstance(perturbation, AttentionPerturbation):
        raise GTRLError(f"perturbation must be an AttentionPerturbation or None, got "
                        f"{type(perturbation).__name__}")
    perturbation.check_model(cfg, kind)
    return _ENCODERS[kind](cfg, image_shape, perturbation)
