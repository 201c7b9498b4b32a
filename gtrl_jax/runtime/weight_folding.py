"""Fold once: an exported actor's weights multiplied out, in float64, into the arrays that the
fast numpy runtime (gtrl_jax/runtime/inference.py) runs on. numpy + standard library only.

Every rewrite is exact algebra (the same function up to float rounding; the plain forward
pass in gtrl_jax/runtime/reference_forward.py is the function as written, and the tests hold the
two together). The encoder's part is its own (`registry.Encoder.fold` of its file under
gtrl_jax/encoders/; GoT and ViT: transformer.py lists the rewrites, among them 1/255 into the
patch embedding, every LayerNorm into the layer after it, attention multiplied out per head,
and ln_out into the actor's first layer); the actor head's ReLU layers are kept as they are.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from gtrl_jax import encoders
from gtrl_jax.runtime import policy_file


@dataclasses.dataclass
class Folded:
    """What the fast runtime runs on (float32 arrays)."""
    kind: str                     # the encoder's registry name
    height: int
    width: int
    in_channels: int
    encoder: Any                  # its Encoder.fold: .encode(image, goal) -> latent
    actor_hidden: list            # [(kernel, bias)], the encoder's last affine map folded in
    mean_w: np.ndarray
    mean_b: np.ndarray


def fold(meta: dict, arrays: dict) -> Folded:
    """The folded arrays of a policy file's (validated) metadata and weights."""
    cfg = policy_file.model_config(meta)
    shape = policy_file.image_shape(meta)
    p = lambda name: np.asarray(arrays[name], np.float32)  # noqa: E731
    hidden = [(p(f"actor/hidden_{i}/kernel"), p(f"actor/hidden_{i}/bias"))
              for i in range(len(cfg.actor_hidden))]
    params = {name[len("encoder/"):]: p(name) for name in arrays if name.startswith("encoder/")}
    encoder, hidden[0] = encoders.get(cfg.encoder).fold(cfg, params, shape, hidden[0])
    return Folded(kind=cfg.encoder, height=shape[0], width=shape[1], in_channels=shape[2],
                  encoder=encoder, actor_hidden=hidden, mean_w=p("actor/mean/kernel"),
                  mean_b=p("actor/mean/bias"))


__all__ = ["Folded", "fold"]
