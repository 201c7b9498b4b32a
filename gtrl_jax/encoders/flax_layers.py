"""The Flax side of the encoders: shared layers, the module that runs a registered encoder's
Flax body, and `make_encoder`. The one module of gtrl_jax/encoders that imports flax and jax
when imported (the encoder files import it inside their `flax_forward`).

Every encoder takes the env's observation dict
    {"image": uint8 (B, H, W, C*K), newest frame in the last C channels,
     "goal":  float32 (B, goal_dim)}
and returns a latent (B, L). Pixels stay uint8 until here; the encoder divides by 255.
`apply(..., return_attention=True)` of an encoder with attention gives (latent, attention), a
tuple with one (B, heads, T, T) array per block from the same forward pass; without it, the
last block computes the readout token alone where only that token reaches the latent (the
same latent, a third fewer MACs at 2 blocks).

Attention perturbation (the paper's study; gtrl_jax/attention_perturbation.py): an encoder
with attention takes an optional `perturbation`; each selected block replaces A by
perturbation(A) before A multiplies v, and `return_attention=True` then returns the attention
AFTER perturbation (what the block really used). With perturbation=None (the default) the
traced program is exactly the unperturbed one: the choice is made in Python at trace time.

Init as the reference PyTorch code: Xavier-uniform Linear weights, PyTorch-default biases
U(±1/sqrt(fan_in)), PyTorch-default Conv2d weights/biases U(±1/sqrt(fan_in)), position
embeddings and class token N(0, 1), LayerNorm scale 1 / bias 0.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from gtrl_common.errors import GTRLError
from gtrl_jax.attention_perturbation import AttentionPerturbation
from gtrl_jax.encoders import registry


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


def compute_dtype(cfg):
    """None (float32 throughout, the paper's) or jnp.bfloat16 for ModelConfig.dtype."""
    return None if cfg.dtype == "float32" else jnp.bfloat16


def cast(x, dtype, compute):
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


def module_inputs(module, obs, kind: str):
    """(image uint8, goal float32) of a transformer encoder module's observation, checked, and
    its attention perturbation checked against the model (at trace time; make_encoder checks
    too, a module built directly is checked here)."""
    inputs = check_observation(obs, module.cfg, module.image_shape)
    if module.perturbation is not None:
        module.perturbation.check_model(module.cfg, kind)
    return inputs


def check_observation(obs, cfg, image_shape: tuple[int, int, int]):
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


def dummy_observation(cfg, image_shape: tuple[int, int, int], batch: int = 1) -> dict:
    """Zero observation of images (H, W, C·K) = image_shape (for init and shape inference)."""
    return {"image": jnp.zeros((batch, *image_shape), jnp.uint8),
            "goal": jnp.zeros((batch, cfg.goal_dim), jnp.float32)}


def patchify(image, grid: tuple[int, int]):
    """uint8 (B, H, W, C) -> float32 (B, rows*cols, ph*pw*C) in [0, 1], row-major patches
    (the order of gtrl_jax/encoders/transformer.py's docstring)."""
    b, h, w, c = image.shape
    rows, cols = grid
    ph, pw = h // rows, w // cols
    x = image.astype(jnp.float32) / 255.0
    x = x.reshape(b, rows, ph, cols, pw, c)
    x = x.transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, rows * cols, ph * pw * c)


def layer_norm(cfg, name: str):
    # use_fast_variance=False: E[(x-mu)^2] as PyTorch, not E[x^2]-mu^2 (cancellation).
    return nn.LayerNorm(epsilon=cfg.ln_eps, use_fast_variance=False, name=name)


class Block(nn.Module):
    """Pre-norm transformer block (gtrl_jax/encoders/transformer.py's equations); returns
    (tokens, attention (B, heads, T, T)).

    With `perturbation`, the softmax output is perturbed before it mixes v, and the returned
    attention is the perturbed one."""
    cfg: object
    perturbation: AttentionPerturbation | None = None

    @nn.compact
    def __call__(self, x, readout_only: bool = False):
        cfg = self.cfg
        dt = compute_dtype(cfg)      # bfloat16: the products and the MLP activation; the
        b, t, _ = x.shape            # residual stream, LayerNorms and softmax stay float32
        inner = cfg.heads * cfg.head_dim
        qkv = Linear(3 * inner, use_bias=False, name="qkv", dtype=dt)(layer_norm(cfg, "ln1")(x))
        q, k, v = (a.reshape(b, t, cfg.heads, cfg.head_dim) for a in jnp.split(qkv, 3, axis=-1))
        if readout_only:
            # Only token 0 (GoT's goal token, ViT's class token) reaches the latent after the
            # last block, and each attention row and each token's MLP depends on its own
            # query alone: the other rows are exactly dropped (half the encoder's work at
            # 2 blocks), keys and values still come from every token.
            q, x, t = q[:, :1], x[:, :1], 1
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(cfg.head_dim)
        attention = jax.nn.softmax(cast(logits, jnp.float32, dt), axis=-1)
        if self.perturbation is not None:       # Python-level: None adds no op to the program
            attention = self.perturbation(attention, jnp)
        mixed = jnp.einsum("bhqk,bkhd->bqhd", cast(attention, dt, dt), v).reshape(b, t, inner)
        x = x + cast(Linear(cfg.dim, name="out", dtype=dt)(mixed), jnp.float32, dt)
        h = Linear(cfg.mlp_dim, name="mlp_in", dtype=dt)(layer_norm(cfg, "ln2")(x))
        h = nn.gelu(h, approximate=not cfg.gelu_exact)
        x = x + cast(Linear(cfg.dim, name="mlp_out", dtype=dt)(h), jnp.float32, dt)
        return x, attention


def run_blocks(cfg, x, perturbation: AttentionPerturbation | None = None,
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


class EncoderModule(nn.Module):
    """A registered encoder as a Flax module: its compact call is the encoder's flax_forward.
    One subclass per kind (`module_class`) names it (GoT, ViT, ConvNet) and sets `kind`."""
    cfg: object                                    # a ModelConfig
    image_shape: tuple[int, int, int]
    perturbation: AttentionPerturbation | None = None
    kind = ""                                      # set by module_class (not a field)

    @nn.compact
    def __call__(self, obs, return_attention: bool = False):
        return registry.get(self.kind).flax_forward(self, obs, return_attention)


@functools.cache
def module_class(kind: str) -> type:
    """The Flax module class of the registered encoder `kind` (one class per kind)."""
    encoder = registry.get(kind)
    return type(encoder.module_name, (EncoderModule,),
                {"kind": kind, "__module__": "gtrl_jax.encoders", "__qualname__": encoder.module_name,
                 "__doc__": f"The {kind!r} encoder as a Flax module (registry.Encoder "
                            f"{kind!r}; `make_encoder` builds it)."})


def make_encoder(cfg, image_shape: tuple[int, int, int], kind: str | None = None,
                 perturbation: AttentionPerturbation | None = None) -> nn.Module:
    """The Flax encoder of `kind` (default: cfg.encoder) for images of (H, W, C·K);
    `.apply({'params': p}, obs)`. `perturbation` (encoders with attention only; GTRLError for
    the others or for blocks the model lacks) perturbs its attention; parameters are the same
    either way."""
    kind = cfg.encoder if kind is None else kind
    image_shape = tuple(int(v) for v in image_shape)
    cfg.check_encoder(kind, image_shape)
    if perturbation is None:
        return module_class(kind)(cfg, image_shape)
    if not isinstance(perturbation, AttentionPerturbation):
        raise GTRLError(f"perturbation must be an AttentionPerturbation or None, got "
                        f"{type(perturbation).__name__}")
    perturbation.check_model(cfg, kind)
    return module_class(kind)(cfg, image_shape, perturbation)
