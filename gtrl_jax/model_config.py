"""`ModelConfig`: every number of the perception + actor/critic networks, jax-free.

It lives apart from the Flax modules so that `gtrl info --help` (and every other `gtrl`
command, whose parsers are all built at start-up) can list the model flags without
importing jax/flax. Defaults are the reference code's actor (docs/REFERENCE.md).

The image geometry is not a model field: the env owns it (EnvConfig image_height,
image_width, channels, frames) and the networks take the observation's image shape
(H, W, C·K) when they are built, as Brax's `make_sac_networks(observation_size, ...)`;
`check_image` says whether a config fits an image shape.

The encoder kinds are gtrl_jax.encoders' registry: its sizes (tokens, latent width) and
checks live in each encoder's file, and the methods here ask the registry.
"""
from __future__ import annotations

import dataclasses
from typing import Literal

from gtrl_common.errors import check
from gtrl_jax.encoders import convnet, registry

# The command line's choices for `encoder` and `critic_encoder`: the kinds registered when
# gtrl_jax.encoders is imported (the built-ins); ModelConfig accepts any registered later too.
EncoderKind = Literal[registry.names()]


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    encoder: EncoderKind = "got"
    """Actor-side encoder: got (Goal-guided Transformer), vit (class-token ViT + goal
    concat) or convnet."""
    grid: tuple[int, int] = (8, 8)
    """Patch grid (rows, cols); H and W must be divisible by it (8x8 at 160x120 -> 15x20 px patches)."""
    dim: int = 32
    """Transformer token width D."""
    blocks: int = 2
    """Transformer blocks (pre-norm MSA + MLP)."""
    heads: int = 4
    """Attention heads per block."""
    head_dim: int = 64
    """Width of each head's q/k/v (q/k/v width = heads*head_dim, independent of D)."""
    mlp_dim: int = 2048
    """Hidden width of each block's MLP."""
    ln_eps: float = 1e-5
    """LayerNorm epsilon."""
    gelu_exact: bool = True
    """GELU with erf (exact, as PyTorch nn.GELU) instead of the tanh approximation."""
    vit_pool: Literal["cls", "mean"] = "cls"
    """ViT readout: cls (learned class token at index 0, where GoT has its goal token) or
    mean over the patch tokens (the reference code's SimpleViT)."""
    vit_posemb: Literal["learned", "sincos"] = "learned"
    """ViT position embedding: learned (as GoT) or fixed 2-D sin-cos over the patches
    (SimpleViT; a class token then gets none)."""
    goal_embed_dim: int = 32
    """ViT/ConvNet: goal -> Linear(2 -> this) concatenated to the image features (reference: 32)."""
    conv_channels: tuple[int, ...] = (16, 64, 256)
    """ConvNet output channels per conv layer (ReLU after each, then global average pool)."""
    conv_kernel: int = 5
    """ConvNet kernel size (square, unpadded)."""
    conv_stride: int = 2
    """ConvNet stride."""
    goal_dim: int = 2
    """Goal-state width (d, dphi)."""
    action_dim: int = 2
    """Action width (v, omega), tanh-squashed to [-1, 1]."""
    actor_hidden: tuple[int, ...] = (128, 128)
    """Actor MLP hidden widths (ReLU) between the latent and the mean/log_std outputs."""
    critic_hidden: tuple[int, ...] = (128, 32)
    """Hidden widths (ReLU) of each of the twin Q heads on (latent, action)."""
    log_std_min: float = -20.0
    """Lower clip of the actor's log standard deviation."""
    log_std_max: float = 2.0
    """Upper clip of the actor's log standard deviation."""
    critic_layout: Literal["shared", "separate"] = "shared"
    """shared: the Q heads read the actor encoder's latent (paper text, DrQ); separate: the
    critic owns an encoder (reference code)."""
    critic_encoder: EncoderKind = "convnet"
    """Encoder kind of the critic in the separate layout (reference code: convnet)."""
    dtype: Literal["float32", "bfloat16"] = "float32"
    """Transformer compute precision: bfloat16 runs the matmuls and the MLP activation in
    bf16 (parameters, optimiser, residual stream, LayerNorm, softmax and log-probs stay
    float32); exports and the robot runtime are float32 either way."""

    def __post_init__(self):
        for name in ("encoder", "critic_encoder"):
            check(registry.find(getattr(self, name)) is not None,
                  f"{name} must be one of {registry.names()}, got {getattr(self, name)!r}")
        check(self.critic_layout in ("shared", "separate"),
              f"critic_layout must be 'shared' or 'separate', got {self.critic_layout!r}")
        check(self.vit_pool in ("cls", "mean"),
              f"vit_pool must be 'cls' or 'mean', got {self.vit_pool!r}")
        check(self.dtype in ("float32", "bfloat16"),
              f"dtype must be 'float32' or 'bfloat16', got {self.dtype!r}")
        check(self.vit_posemb in ("learned", "sincos"),
              f"vit_posemb must be 'learned' or 'sincos', got {self.vit_posemb!r}")
        for name in ("dim", "heads", "head_dim", "mlp_dim", "goal_embed_dim", "conv_kernel", "conv_stride",
                     "goal_dim", "action_dim"):
            value = getattr(self, name)
            check(_is_int(value) and value > 0, f"{name} must be a positive integer, got {value!r}")
        check(_is_int(self.blocks) and self.blocks >= 1,
              f"blocks must be an integer >= 1, got {self.blocks!r} (with 0 blocks the latent "
              f"is the goal/class token alone and ignores the image: the reference DIL bug)")
        for name in ("grid", "conv_channels", "actor_hidden", "critic_hidden"):
            value = getattr(self, name)
            check(isinstance(value, tuple) and len(value) >= 1
                  and all(_is_int(v) and v > 0 for v in value),
                  f"{name} must be a non-empty tuple of positive integers, got {value!r}")
        check(len(self.grid) == 2, f"grid must be (rows, cols), got {self.grid!r}")
        check(isinstance(self.ln_eps, (int, float)) and self.ln_eps > 0,
              f"ln_eps must be > 0, got {self.ln_eps!r}")
        check(self.log_std_min < self.log_std_max,
              f"log_std_min ({self.log_std_min}) must be below log_std_max ({self.log_std_max})")
        for kind in self.encoder_kinds:
            self.check_encoder(kind)

    def check_encoder(self, kind: str, image_shape: tuple[int, int, int] | None = None) -> None:
        """Raise GTRLError unless this config can build an encoder of `kind` (for images of
        `image_shape` = (H, W, C·K) when given)."""
        registry.get(kind).check(self, image_shape)

    def check_image(self, image_shape: tuple[int, int, int]) -> None:
        """Raise GTRLError unless every encoder of this config fits images of (H, W, C·K)."""
        check(len(image_shape) == 3 and all(_is_int(v) and v > 0 for v in image_shape),
              f"image shape must be (H, W, channels*frames) positive integers, got {image_shape!r}")
        for kind in self.encoder_kinds:
            self.check_encoder(kind, tuple(image_shape))

    @property
    def encoder_kinds(self) -> tuple[str, ...]:
        """The encoder kinds this config builds (actor's, plus the critic's when separate)."""
        if self.critic_layout == "separate":
            return (self.encoder, self.critic_encoder)
        return (self.encoder,)

    def patch_size(self, image_shape) -> tuple[int, int]:
        """(patch height, patch width) in pixels for images of (H, W, C·K)."""
        return image_shape[0] // self.grid[0], image_shape[1] // self.grid[1]

    @property
    def num_patches(self) -> int:
        return self.grid[0] * self.grid[1]

    def patch_dim(self, image_shape) -> int:
        """Length of one flattened patch: ph * pw * C·K."""
        ph, pw = self.patch_size(image_shape)
        return ph * pw * image_shape[2]

    def conv_feature_size(self, image_shape) -> tuple[int, int]:
        """(h, w) of the last ConvNet feature map before global average pooling."""
        return convnet.feature_size(self, image_shape)

    def tokens(self, kind: str) -> int:
        """Sequence length T of the attention maps of an encoder with attention (GoT: goal
        token + patches; ViT: class token + patches, or the patches alone when mean-pooled)."""
        encoder = registry.get(kind)
        check(encoder.attention, f"the {kind!r} encoder has no attention, hence no tokens")
        return encoder.tokens(self)

    def latent_dim(self, kind: str) -> int:
        """Width of an encoder's output latent (ViT/ConvNet include the goal embedding)."""
        return registry.get(kind).latent_dim(self)
