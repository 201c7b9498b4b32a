"""The encoder registry: every encoder kind by name, with what training, the policy file and
the robot runtime need of it. Standard library only.

An encoder is one file that ends with `register(Encoder(name=..., ...))`; its functions take
`cfg`, a ModelConfig on the training side or, in the robot runtime, the same fields read from
a policy file's metadata (`policy_file.model_config`): they read only its attributes.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

_REGISTRY: dict[str, "Encoder"] = {}


def _no_readout(cfg) -> bool:
    return False


@dataclasses.dataclass(frozen=True)
class Encoder:
    """One encoder kind: each field is one of its parts (signatures below)."""

    name: str
    """Kind name: ModelConfig.encoder / critic_encoder and a policy file's model.encoder."""
    module_name: str
    """Name of its Flax module class, exported by gtrl_jax.encoders (GoT, ViT, ConvNet)."""
    latent_dim: Callable[[Any], int]
    """cfg -> width of the latent it returns (what the actor head and the Q heads read)."""
    check: Callable[[Any, tuple | None], None]
    """(cfg, image_shape or None) -> None; raises GTRLError (`check` below) unless cfg can
    build it, for images of (H, W, C·K) = image_shape when given."""
    flax_forward: Callable[..., Any]
    """(module, obs, return_attention) -> latent (B, latent_dim), or (latent, attention per
    block) for an encoder with attention: the body of its Flax module's compact __call__.
    `module` has the fields cfg, image_shape and perturbation; the layers it creates (named)
    and module.param(...) make its parameter tree. It imports flax itself (numpy-only
    importers of the registry never call it)."""
    param_shapes: Callable[[Any, tuple], dict]
    """(cfg, image_shape) -> {name: shape} of every parameter, named as in its Flax tree
    ('block_0/qkv/kernel'); a policy file holds them under 'encoder/'."""
    check_meta: Callable[[Any, dict, dict], None]
    """(c, model, meta) -> None: the type and range checks of the metadata fields it reads
    (model: the file's raw `model` dict, meta: the whole metadata), through the checker `c`
    of gtrl_jax/runtime/policy_file.py (c.integer, c.number, c.choice, c.int_list, c.fail);
    fields every encoder reads (goal_dim, ln_eps, ...) are checked there."""
    fold: Callable[[Any, dict, tuple, tuple], tuple]
    """(cfg, params, image_shape, actor_first) -> (folded, actor_first): the weights
    rearranged once for the robot runtime. params: {name: float32 array} as param_shapes
    names them; actor_first: the actor's first (kernel, bias), returned changed when the
    encoder folds its last affine map into it. `folded.encode(image, goal)` is the fast numpy
    forward pass: uint8 (H, W, C·K) and float32 (goal_dim,) -> float32 (latent_dim,); its
    dataclass fields (when it is one) are checked for non-finite weights at load."""
    tokens: Callable[[Any], int] | None = None
    """cfg -> sequence length T of its attention maps (B, heads, T, T); None: no attention
    (no attention maps, no attention perturbation)."""
    readout_token: Callable[[Any], bool] = _no_readout
    """cfg -> whether token 0 alone reaches the latent (GoT's goal token, ViT's class token):
    its attention row is the goal-attention readout."""

    @property
    def attention(self) -> bool:
        """Whether it has attention (blocks of heads whose maps `return_attention` gives)."""
        return self.tokens is not None


def register(encoder: Encoder) -> Encoder:
    """Add `encoder` under its name (ValueError if another encoder has that name)."""
    if not isinstance(encoder, Encoder):
        raise TypeError(f"register needs an Encoder, got {type(encoder).__name__}")
    held = _REGISTRY.get(encoder.name)
    if held is not None and held is not encoder:
        raise ValueError(f"an encoder named {encoder.name!r} is registered already")
    _REGISTRY[encoder.name] = encoder
    return encoder


def names() -> tuple[str, ...]:
    """Registered kind names, built-ins first (got, vit, convnet), in registration order."""
    return tuple(_REGISTRY)


def find(name) -> Encoder | None:
    """The encoder registered as `name`, or None."""
    return _REGISTRY.get(name) if isinstance(name, str) else None


def get(name) -> Encoder:
    """The encoder registered as `name`; GTRLError naming the registered ones otherwise."""
    encoder = find(name)
    check(encoder is not None, f"unknown encoder {name!r}; choose one of {names()}")
    return encoder


def by_module_name(module_name: str) -> Encoder | None:
    """The encoder whose Flax module class is called `module_name`, or None."""
    return next((e for e in _REGISTRY.values() if e.module_name == module_name), None)


def check(condition: bool, message: str) -> None:
    """GTRLError(message) unless condition holds: the config checks of the encoders."""
    if not condition:
        # Imported on failure only: the robot runtime imports the encoders but never
        # gtrl_common (numpy and the standard library only).
        from gtrl_common.errors import GTRLError  # robot: numpy-only at import
        raise GTRLError(message)


# --- parameter shapes every encoder file writes the same way ------------------------------

def linear_shapes(name: str, n_in: int, n_out: int, bias: bool = True) -> dict:
    """{name/kernel: (n_in, n_out)[, name/bias: (n_out,)]}: a Linear layer's parameters."""
    out = {f"{name}/kernel": (n_in, n_out)}
    if bias:
        out[f"{name}/bias"] = (n_out,)
    return out


def norm_shapes(name: str, dim: int) -> dict:
    """{name/scale, name/bias: (dim,)}: a LayerNorm's parameters."""
    return {f"{name}/scale": (dim,), f"{name}/bias": (dim,)}
