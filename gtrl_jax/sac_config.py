"""`SACConfig`: the numbers of one SAC update (jax-free, as model_config.py), held by the
training config as `TrainConfig.sac` (flags `--sac.actor-lr` etc.).

Each field says on itself how far it may vary inside one compiled program (rejax style, in the
field's metadata under `VARIES`):

- `AGENT`: may differ between the agents of one program. gtrl_jax.sac passes these as traced
  per-agent arrays (`sac.Rates`, vmapped like the seeds); they are what `gtrl train --sweep`
  may vary (train_config.SWEEPABLE).
- `RUN`: may differ between runs that share one program, the same for all its agents
  (`sac.HotStart`: a hot-started run and one from scratch compile once).
- unmarked: compiled into the program; a change compiles another one.

`sac.Rates`, `sac.HotStart`, `SWEEPABLE` and the fields the program key (train/loop.py)
leaves out all come from these marks.
"""
from __future__ import annotations

import dataclasses
import math
import typing

from gtrl_common.errors import check

VARIES = "varies"     # the metadata key of the marks
AGENT = "agent"       # differs between the agents of one program (traced per agent)
RUN = "run"           # differs between runs of one program (traced, shared by its agents)


def _field(default, varies: str | None = None):
    return dataclasses.field(default=default, metadata={VARIES: varies} if varies else {})


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """The optimisation numbers of one SAC update (defaults: docs/REFERENCE.md)."""
    actor_lr: float = _field(1e-3, AGENT)
    """Adam learning rate of the actor."""
    critic_lr: float = _field(1e-3, AGENT)
    """Adam learning rate of the critic (and of the encoder in the shared layout)."""
    alpha_lr: float = _field(1e-4, AGENT)
    """Adam learning rate of log alpha."""
    gamma: float = _field(0.99, AGENT)
    """Discount factor (reference code: 0.999, under which roaming outweighs arriving: docs/REFERENCE.md)."""
    tau: float = _field(0.005, AGENT)
    """Polyak rate of the target critic."""
    target_every: int = _field(1)
    """Gradient steps between target-critic updates."""
    init_alpha: float = _field(1.0, RUN)
    """Initial entropy temperature alpha."""
    target_entropy: typing.Optional[float] = _field(None)
    """Entropy target of the temperature loss; None = -action_dim (-2)."""
    actor_delay: int = _field(0, RUN)
    """SAC updates at the start that train only the critic (actor and alpha stay): a critic warm-up before a pre-trained actor follows it."""
    bc_weight: float = _field(0.0, RUN)
    """Behaviour term of the actor loss, w * mean|Q| * ||tanh(mu) - a_replay||^2 (TD3+BC's, w = 1/2.5): keeps a hot-started actor near its data; 0 = plain SAC."""
    bc_decay: int = _field(1, RUN)
    """SAC updates over which bc_weight fades linearly to 0 once the actor moves (after actor_delay)."""
    two_encoder_passes: bool = _field(False)
    """Shared critic layout: 2 encoder forward passes per SAC update instead of 4 (next action from the target encoder's latent; the actor loss reuses the critic's latent of s)."""

    def __post_init__(self):
        label = lambda name: f"sac.{name}"
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha"):
            value = getattr(self, name)
            check(_is_number(value) and value > 0,
                  f"{label(name)} must be a finite number > 0, got {value!r}")
        check(_is_number(self.gamma) and 0 <= self.gamma < 1,
              f"{label('gamma')} must be in [0, 1), got {self.gamma!r}")
        check(_is_number(self.tau) and 0 < self.tau <= 1,
              f"{label('tau')} must be in (0, 1], got {self.tau!r}")
        for name, low in (("target_every", 1), ("bc_decay", 1), ("actor_delay", 0)):
            value = getattr(self, name)
            check(_is_int(value) and value >= low,
                  f"{label(name)} must be an integer >= {low}, got {value!r}")
        check(_is_number(self.bc_weight) and self.bc_weight >= 0,
              f"{label('bc_weight')} must be a finite number >= 0, got {self.bc_weight!r}")
        check(self.target_entropy is None or _is_number(self.target_entropy),
              f"{label('target_entropy')} must be finite or None, got {self.target_entropy!r}")
        check(isinstance(self.two_encoder_passes, bool),
              f"{label('two_encoder_passes')} must be true or false, got "
              f"{self.two_encoder_passes!r}")


def marked(varies: str) -> tuple[str, ...]:
    """The SACConfig fields with this mark (AGENT or RUN), in field order."""
    return tuple(f.name for f in dataclasses.fields(SACConfig) if f.metadata.get(VARIES) == varies)


FIELDS = tuple(f.name for f in dataclasses.fields(SACConfig))
