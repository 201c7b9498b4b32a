"""A ModelConfig together with the env's image geometry, for tests that build networks directly.

The networks take the image shape from the env (`make_networks(cfg, image_shape)`); tests that
have no env keep the geometry next to the model here, and the float64 references read both
through one object (`spec.image_height`, `spec.dim`, ...)."""
from __future__ import annotations

import dataclasses

from gtrl_jax.model_config import ModelConfig

GEOMETRY = ("image_height", "image_width", "channels", "frames")
IMAGE_DEFAULTS = dict(image_height=120, image_width=160, channels=3, frames=4)


@dataclasses.dataclass(frozen=True)
class Spec:
    model: ModelConfig
    image_height: int
    image_width: int
    channels: int
    frames: int

    def __getattr__(self, name):          # every ModelConfig field and method
        return getattr(self.model, name)

    @property
    def in_channels(self) -> int:
        return self.channels * self.frames

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return self.image_height, self.image_width, self.in_channels

    @property
    def patch_size(self) -> tuple[int, int]:
        return self.model.patch_size(self.image_shape)

    @property
    def patch_dim(self) -> int:
        return self.model.patch_dim(self.image_shape)

    @property
    def conv_feature_size(self) -> tuple[int, int]:
        return self.model.conv_feature_size(self.image_shape)

    @property
    def env_config(self):
        """An EnvConfig with this geometry (what exports read the image size from)."""
        from envs.env_config import EnvConfig
        return EnvConfig(**{k: getattr(self, k) for k in GEOMETRY})


def spec(**fields) -> Spec:
    """Spec from ModelConfig fields plus image_height/image_width/channels/frames."""
    image = {k: fields.pop(k, IMAGE_DEFAULTS[k]) for k in GEOMETRY}
    return Spec(ModelConfig(**fields), **image)
