"""Image + goal encoders: GoT (the paper's), a class-token ViT and the reference ConvNet, each
in one file, found by kind name through a registry.

    gtrl_jax/encoders/
      registry.py     `Encoder` (the parts an encoder has), `register`, `get`, `names`
      got.py          GoT      \
      vit.py          ViT       } one file per encoder kind: all of its parts
      convnet.py      ConvNet  /
      transformer.py  what GoT and ViT share: the transformer's sizes, folding, fast pass
      flax_layers.py  the Flax side: Linear, Conv, Block, ..., `make_encoder`

An encoder file holds every part of its kind (registry.Encoder lists them): its sizes and
config checks (ModelConfig fields it reads, latent width, attention tokens), its Flax module's
body (`flax_forward`), its parameter shapes and metadata checks for the policy file, and its
folding and fast numpy forward pass for the robot runtime; it ends with
`register(Encoder(...))`. Adding an encoder is one such file, imported once (here for the
built-ins; tests/toy_encoder.py is a minimal one).

One file, two worlds: the robot runtime (gtrl_jax/runtime) reads the same files and must
import numpy and the standard library only. So an encoder file imports numpy, the standard
library and this package's numpy modules when it is imported, and flax/jax only inside
`flax_forward`, which runs while a Flax module is traced (training side). The Flax module
classes are built from the registry on first use: `gtrl_jax.encoders.GoT` (and every Flax name
below) is looked up lazily (PEP 562), so `import gtrl_jax.encoders` costs no jax import.

The float64 forward pass written plainly (gtrl_jax/runtime/reference_forward.py) and the tests'
independent reference (tests/numpy_reference.py) are not part of the registry: each is one
readable file of the built-in encoders, written from the equations, so that the fast pass and
the Flax modules are checked against code they do not share.
"""
from __future__ import annotations

from gtrl_jax.encoders import registry
# The built-ins register on import, in this order (the order of names() and the CLI choices).
from gtrl_jax.encoders import got  # noqa: F401
from gtrl_jax.encoders import vit  # noqa: F401
from gtrl_jax.encoders import convnet  # noqa: F401
from gtrl_jax.encoders.registry import Encoder, find, get, names, register
from gtrl_jax.encoders.vit import sincos_posemb

# Names of gtrl_jax.encoders.flax_layers, imported (with flax and jax) on first use.
_FLAX_NAMES = ("make_encoder", "Linear", "Conv", "Block", "conv_valid", "patchify",
               "check_observation", "dummy_observation", "compute_dtype", "module_class")

__all__ = ["Encoder", "register", "get", "find", "names", "sincos_posemb", *_FLAX_NAMES,
           "GoT", "ViT", "ConvNet"]


def __getattr__(name: str):
    if name in _FLAX_NAMES:
        from gtrl_jax.encoders import flax_layers  # robot: numpy-only at import
        return getattr(flax_layers, name)
    encoder = registry.by_module_name(name)
    if encoder is not None:       # GoT, ViT, ConvNet and any registered encoder's module
        from gtrl_jax.encoders import flax_layers  # robot: numpy-only at import
        return flax_layers.module_class(encoder.name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
