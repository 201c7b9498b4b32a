"""`TrainConfig` (frozen, validated) and the named presets `paper`, `fast`, `smoke`, `demo`.

A TrainConfig nests the env's `EnvConfig` (field `env`), the networks' `ModelConfig` (field
`model`) and the SAC update's `SACConfig` (field `sac`). On the command line every field is a
flag: `--batch-size 64` for training fields, `--env.image-width 80` for env fields,
`--model.blocks 4` for model fields and `--sac.actor-lr 3e-4` for SAC fields, layered over a
preset by `build`. Configs written before the SAC fields were grouped (flat `actor_lr` etc.)
still load: `legacy_overrides`. The env owns the image geometry; the networks are built for the
env's observation shape.

Imports no jax (the CLI builds every parser at start-up).
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import struct
import textwrap
import typing

from gtrl_common import dataclass_flags
from gtrl_common.errors import check
from gtrl_common.errors import GTRLError
from envs.env_config import EnvConfig
from envs.env_config import from_dict as env_from_dict
from gtrl_jax import sac_config
from gtrl_jax.model_config import ModelConfig
from gtrl_jax.sac_config import SACConfig

# ModelConfig fields of older run folders: the image geometry now lives in EnvConfig alone.
_LEGACY_MODEL_FIELDS = ("image_height", "image_width", "channels", "frames")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    world: str = "lab"
    """World to train in: a name under envs/worlds/ (lab, office, open_room, ...) or a path to a world JSON."""
    seeds: int = 1
    """Independent agents trained together in one vmapped program (paper: 5 for learning curves)."""
    seed: int = 0
    """Base random seed; agent i uses seed + i, so agent i of a multi-seed run equals a 1-seed run with seed + i."""
    num_envs: int = 1
    """Parallel envs per agent."""
    total_steps: int = 100_000
    """Env steps per agent (all its envs together), rounded up to whole chunks (paper: 500 episodes x <= 200 steps)."""
    chunk_steps: int = 1_000
    """Env steps per agent in one compiled chunk; Python logs and checkpoints only between chunks."""
    buffer_size: int = 20_000
    """Replay frame slots per agent (each episode costs one extra slot for its first frame)."""
    batch_size: int = 32
    """Transitions per SAC gradient step."""
    updates_per_step: int = 1
    """SAC gradient steps per vectorised env step (update-to-data ratio = this / num_envs)."""
    learning_starts: int = 1
    """Transitions in the replay before the first gradient step (reference: from the first one)."""
    random_steps: int = 0
    """Env steps per agent with uniform random actions before the policy acts (reference: 0)."""
    checkpoint_every: int = 10
    """Chunks between checkpoints (the last chunk is always saved); 0 = only at the end."""
    keep_checkpoints: int = 3
    """Newest checkpoints kept in RUN/checkpoints/."""
    progress: bool = True
    """Show a progress bar."""
    fast_compile: bool = False
    """Compile with XLA backend optimisation level 0: about 2x faster compiles, slower steps (tests, tiny CPU runs)."""
    eval_every: int = 0
    """Chunks between evaluations on the fixed evaluation set during training (success in metrics.csv and TensorBoard, the best agent kept as RUN/best/); 0 = off."""
    eval_seeds: int = 5
    """Evaluation seeds of each evaluation during training (the first ones of `gtrl eval`'s fixed set)."""
    eval_episodes: int = 10
    """Episodes per evaluation seed of each evaluation during training."""
    stop_at_success: typing.Optional[float] = None
    """Stop the run (with a checkpoint) once an evaluation's success rate, mean over agents, reaches this; None = train to total_steps."""
    sweep: tuple[str, ...] = ()
    """Hyper-parameters that differ between the agents of one vmapped program, NAME=V1,V2,... (NAME: a SAC field marked per-agent: actor_lr, critic_lr, alpha_lr, gamma, tau): the agents run every combination, agent i the (i mod combinations)-th; seeds must be a multiple of the combinations."""
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)
    """SAC update fields (flags --sac.NAME)."""
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    """Env fields (flags --env.NAME)."""
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    """Network fields (flags --model.NAME), built for the env's image shape."""

    def __post_init__(self):
        for name in ("seeds", "num_envs", "total_steps", "chunk_steps", "buffer_size",
                     "batch_size", "keep_checkpoints", "eval_seeds", "eval_episodes"):
            value = getattr(self, name)
            check(_is_int(value) and value >= 1, f"{name} must be an integer >= 1, got {value!r}")
        for name in ("updates_per_step", "learning_starts", "random_steps", "checkpoint_every",
                     "seed", "eval_every"):
            value = getattr(self, name)
            check(_is_int(value) and value >= 0, f"{name} must be an integer >= 0, got {value!r}")
        check(self.chunk_steps % self.num_envs == 0,
              f"chunk_steps ({self.chunk_steps}) must be a multiple of num_envs ({self.num_envs}): "
              f"each iteration steps all envs once")
        check(self.buffer_size // self.num_envs >= self.env.frames + 2,
              f"buffer_size {self.buffer_size} is too small for {self.num_envs} envs "
              f"(each env's replay stream needs >= frames + 2 = {self.env.frames + 2} slots)")
        check(isinstance(self.sac, SACConfig), f"sac must be a SACConfig, got {type(self.sac)}")
        target = self.stop_at_success
        check(target is None or (isinstance(target, (int, float)) and not isinstance(target, bool)
                                 and 0 < target <= 1),
              f"stop_at_success must be a success rate in (0, 1] or None, got {target!r}")
        check(target is None or self.eval_every > 0,
              "stop_at_success needs evaluations during training: set eval_every (chunks)")
        check(isinstance(self.sweep, tuple) and all(isinstance(e, str) for e in self.sweep),
              f"sweep must be a tuple of 'NAME=V1,V2,...' strings, got {self.sweep!r}")
        settings = self.sweep_settings            # parses every value
        for setting in settings:   # each combination must be a valid config of its own
            if setting:
                try:
                    dataclasses.replace(self, sweep=(), sac=dataclasses.replace(self.sac,
                                                                                **setting))
                except GTRLError as e:
                    raise GTRLError(f"sweep combination {setting}: {e}") from None
        check(self.seeds % len(settings) == 0,
              f"sweep has {len(settings)} combinations; seeds ({self.seeds}) must be a multiple of "
              f"that (seeds {len(settings)}: one agent each; agent i runs combination "
              f"i mod {len(settings)})")
        check(isinstance(self.world, str) and self.world != "", "world must be a name or a path")
        check(isinstance(self.env, EnvConfig), f"env must be an EnvConfig, got {type(self.env)}")
        check(isinstance(self.model, ModelConfig),
              f"model must be a ModelConfig, got {type(self.model)}")
        self.model.check_image(self.image_shape)

    @property
    def sweep_settings(self) -> list[dict]:
        """The sweep's combinations, {NAME: value} each, in grid order (the last name varies
        fastest); [{}] without a sweep."""
        grid = parse_sweep(self.sweep)
        return [dict(zip(grid, values)) for values in itertools.product(*grid.values())]

    def agent_rates(self) -> list[dict]:
        """Per agent, the value of every SWEEPABLE field (its combination's, else the config's)."""
        settings = self.sweep_settings
        return [{**{k: getattr(self.sac, k) for k in SWEEPABLE}, **settings[i % len(settings)]}
                for i in range(self.seeds)]

    @property
    def num_chunks(self) -> int:
        """Chunks of chunk_steps that cover total_steps."""
        return -(-self.total_steps // self.chunk_steps)

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """(H, W, C·K) of the env's observation images: what the networks are built for
        (`EnvConfig.image_shape`)."""
        return self.env.image_shape

    def to_dict(self) -> dict:
        return dataclass_flags.to_dict(self)


def describe(cfg: TrainConfig, width: int = 100) -> str:
    """The resolved config in NAME=value lines: every training and sac. field, and the env.
    and model. fields that differ from their defaults (the run folder's config.json holds them
    all)."""
    def text(value):
        return value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))

    d = cfg.to_dict()
    default = {"env": dataclass_flags.to_dict(EnvConfig()),
               "model": dataclass_flags.to_dict(ModelConfig())}
    sac = {f"sac.{k}": v for k, v in d.pop("sac").items()}
    groups = [("", {**{k: v for k, v in d.items() if k not in default}, **sac})]
    groups += [(f"{part}.", {k: v for k, v in d[part].items() if text(v) != text(default[part][k])})
               for part in default]
    parts = []
    for label, fields in groups:
        line = " ".join(f"{label}{k}={text(v)}" for k, v in fields.items())
        if label:
            line = f"{label}* differing from the defaults: {line or 'none'}"
        parts.append(textwrap.fill(line, width, initial_indent="  ", subsequent_indent="    ",
                                   break_on_hyphens=False))
    return "\n".join(parts)


def objective_warnings(cfg: TrainConfig) -> list[str]:
    """Warnings about the objective a config sets (not errors: reproducing the reference code's
    setting is legitimate). One today: a discount under which driving on without arriving is
    worth more than arriving (envs.reward.horizon_values), checked for every agent's gamma."""
    from envs.reward import horizon_values  # start-up: gtrl --help imports this module (jax)
    out = []
    for gamma in sorted({rates["gamma"] for rates in cfg.agent_rates()}):
        v = horizon_values(cfg.env, gamma)
        if v["driving_on"] > v["reaching_goal"]:
            out.append(
                f"sac.gamma={gamma:g}: driving on at v_max is worth v_max/(1-gamma) = "
                f"{v['driving_on']:.0f}, more than reaching the farthest goal "
                f"({v['reaching_goal']:.0f}); time-outs bootstrap, so the agents can learn to "
                f"roam instead of arriving (docs/REFERENCE.md, discount); 0.99 keeps the goal "
                f"worth more")
    return out


# Fields a sweep may vary between the agents of one program: the SACConfig fields marked AGENT,
# which reach it as per-agent arrays (gtrl_jax.sac.Rates), not as constants, so they vmap like
# the seeds. A sweep entry names one as NAME or sac.NAME.
SWEEPABLE = sac_config.marked(sac_config.AGENT)


def parse_sweep(entries) -> dict[str, tuple[float, ...]]:
    """{NAME: (values...)} from NAME=V1,V2,... entries (GTRLError naming what is wrong)."""
    grid = {}
    for entry in entries:
        name, eq, values = str(entry).partition("=")
        name = name.strip().replace("-", "_").removeprefix("sac.")
        if not eq or name not in SWEEPABLE:
            raise GTRLError(f"sweep entry {entry!r}: expected NAME=V1,V2,... with NAME one of "
                            f"{list(SWEEPABLE)}")
        if name in grid:
            raise GTRLError(f"sweep entry {entry!r}: {name} is swept twice")
        try:
            grid[name] = tuple(float(v) for v in values.split(","))
        except ValueError:
            raise GTRLError(f"sweep entry {entry!r}: values must be numbers separated by commas "
                            f"(e.g. actor_lr=1e-3,3e-4)") from None
        if len({struct.pack("f", v) for v in grid[name]}) != len(grid[name]):  # as float32
            raise GTRLError(f"sweep entry {entry!r}: a value is repeated (in float32)")
    return grid


# What `gtrl train --init` changes, unless a flag sets the field: the hot start from a
# pre-trained actor (measured in bench/hot_start.py, bench/RESULTS.md). Uniform-random warm-up
# actions would throw the pre-training away; the Q heads learn the pre-trained policy's values
# on its frozen features for a few hundred updates before the actor (and the shared encoder)
# move; the entropy bonus starts small; a behaviour term keeps the actor near its data while it
# starts to follow the critic, fading out over 500 updates.
HOT_START = {"random_steps": 0, "sac.actor_delay": 500, "sac.init_alpha": 0.05,
             "sac.bc_weight": 0.4, "sac.bc_decay": 500}


def hot_start(cfg: "TrainConfig", explicit) -> "TrainConfig":
    """cfg with HOT_START applied to the fields that `explicit` (the user's overrides, dotted
    names as `dataclass_flags.overrides` gives them) leaves."""
    explicit = legacy_overrides(dict.fromkeys(explicit))
    return dataclass_flags.replace(cfg, **{k: v for k, v in HOT_START.items() if k not in explicit})


def field_value(cfg: "TrainConfig", name: str):
    """The value of a training field by its dotted name (`batch_size`, `sac.actor_lr`)."""
    value = cfg
    for part in name.split("."):
        value = getattr(value, part)
    return value


def legacy_overrides(train: dict) -> dict:
    """Training overrides by name with a flat SAC field of an older config (`actor_lr`, as
    config.json, study folders and sweep specs wrote them before the group) renamed to its
    `sac.actor_lr`; a `sac` dict of the fields stays as it is."""
    return {(f"sac.{k}" if k in sac_config.FIELDS else k): v for k, v in train.items()}


def _tupled(cls, values: dict) -> dict:
    """JSON lists back to tuples where the dataclass field is a tuple."""
    hints = typing.get_type_hints(cls)
    out = {}
    for k, v in values.items():
        if isinstance(v, list) and typing.get_origin(hints.get(k)) is tuple:
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        out[k] = v
    return out


def build(base: TrainConfig, train: dict | None = None, env: dict | None = None,
          model: dict | None = None) -> TrainConfig:
    """`base` with overrides of training, env and model fields (validated once, at the end)."""
    train, env, model = legacy_overrides(train or {}), dict(env or {}), dict(model or {})
    for key in ("env", "model"):
        if key in train:
            raise GTRLError(f"set env/model fields through the env/model overrides, not the "
                            f"training field {key!r}")
    env_cfg = dataclass_flags.replace(base.env, **env)
    model_cfg = dataclass_flags.replace(base.model, **model)
    return dataclass_flags.replace(base, env=env_cfg, model=model_cfg, **train)


def from_dict(d: dict) -> TrainConfig:
    """Inverse of `TrainConfig.to_dict` (the run folder's config.json), also of one written
    with the flat SAC fields (actor_lr, ... at the top level) of older run folders."""
    d = dict(d)
    try:
        env = env_from_dict(d.pop("env", {}))   # also a flat dr_* one of older run folders
        model = {k: v for k, v in d.pop("model", {}).items() if k not in _LEGACY_MODEL_FIELDS}
        model = ModelConfig(**_tupled(ModelConfig, model))
        flat = {k: d.pop(k) for k in list(d) if k in sac_config.FIELDS}
        sac = SACConfig(**{**flat, **d.pop("sac", {})})
        return TrainConfig(env=env, model=model, sac=sac, **_tupled(TrainConfig, d))
    except TypeError as e:
        raise GTRLError(f"config does not match this version of gtrl ({e}); start a new run "
                        f"folder") from None


def from_file(path) -> tuple[TrainConfig, set]:
    """(TrainConfig, the training fields the file sets) from a JSON file as `gtrl train
    --print-config` writes it (or a run folder's config.json); fields it leaves out keep their
    defaults. GTRLError naming what is wrong."""
    where = f"config file {str(path)!r}"
    try:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except OSError as e:
        raise GTRLError(f"cannot read {where} ({e.strerror})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise GTRLError(f"{where} is not JSON ({e}); write one with `gtrl train "
                        f"--print-config ... > FILE`") from None
    if not isinstance(d, dict):
        raise GTRLError(f"{where} must hold a JSON object (as --print-config writes it)")
    d.pop("_preset", None)                    # a run folder's config.json
    known = {f.name for f in dataclasses.fields(TrainConfig)} | set(sac_config.FIELDS)
    for part, cls in (("env", EnvConfig), ("model", ModelConfig), ("sac", SACConfig)):
        if not isinstance(d.get(part, {}), dict):
            raise GTRLError(f"{where}: {part!r} must be an object of {cls.__name__} fields")
        fields = {f.name for f in dataclasses.fields(cls)} | (
            set(_LEGACY_MODEL_FIELDS) if part == "model" else set())
        unknown = sorted(set(d.get(part, {})) - fields)
        if unknown:
            raise GTRLError(f"{where}: unknown {part} field(s) {unknown}")
    unknown = sorted(set(d) - known)
    if unknown:
        raise GTRLError(f"{where}: unknown field(s) {unknown}")
    try:
        explicit = {f"sac.{k}" for k in d.get("sac", {})} | set(legacy_overrides(d))
        return from_dict(d), explicit - {"env", "model", "sac"}
    except GTRLError as e:
        raise GTRLError(f"{where}: {e}") from None


def _preset(world: str, env: dict, model: dict, **train) -> TrainConfig:
    return TrainConfig(world=world, env=EnvConfig(**env), model=ModelConfig(**model), **train)


def _presets() -> dict[str, TrainConfig]:
    tiny_model = dict(grid=(4, 4), dim=8, blocks=1, heads=1, head_dim=8, mlp_dim=16,
                      actor_hidden=(16, 16), critic_hidden=(16, 8), conv_channels=(4, 8),
                      conv_kernel=3, goal_embed_dim=8)
    near_goals = dict(goal_min_distance=1.0, goal_max_distance=3.0)
    return {
        # docs/REFERENCE.md: 1 env, batch 32, buffer 20 k, lr 1e-3 / 1e-3 / 1e-4 (alpha), tau
        # 0.005 every step, one update per env step, 100 k env steps (500 x <= 200); gamma 0.99,
        # not the reference code's 0.999 (docs/REFERENCE.md, discount).
        "paper": TrainConfig(),
        # GPU: 64 envs, 8 updates of batch 256 per vector step = the paper's replay ratio
        # (32 sampled transitions per env step) in 8x fewer, 8x larger batches. Provisional:
        # not yet tuned for learning speed on a GPU.
        "fast": _preset("lab", {}, {}, num_envs=64, total_steps=1_000_000, chunk_steps=16_384,
                        buffer_size=100_000, batch_size=256, updates_per_step=8,
                        learning_starts=2_048, random_steps=4_096, checkpoint_every=5),
        # CI / laptop: tiny image and model, a few hundred steps; the whole run takes seconds.
        "smoke": _preset("open_room", dict(image_width=16, image_height=12, max_steps=30,
                                           **near_goals), tiny_model,
                         num_envs=2, total_steps=200, chunk_steps=100, buffer_size=256,
                         batch_size=16, learning_starts=16, checkpoint_every=1,
                         keep_checkpoints=2, fast_compile=True),
        # `make demo`: a CPU-sized run on the open room with near goals (~minutes on 2 cores).
        "demo": _preset("open_room", dict(image_width=32, image_height=24, max_steps=60,
                                          **near_goals),
                        dict(tiny_model, dim=16, heads=2, head_dim=8, mlp_dim=64,
                             actor_hidden=(64, 64), critic_hidden=(64, 32)),
                        num_envs=16, total_steps=40_000, chunk_steps=2_048, buffer_size=20_000,
                        batch_size=128, updates_per_step=2, learning_starts=512,
                        random_steps=1_024, checkpoint_every=5),
        # the paper's setting in the lab with 8 pedestrians walking it (envs/pedestrians.py)
        "lab-crowd": _preset("lab", dict(pedestrians=8), {}),
    }


PRESETS: dict[str, TrainConfig] = _presets()


def preset(name: str) -> TrainConfig:
    """The named preset (GTRLError listing the valid names otherwise)."""
    if name not in PRESETS:
        raise GTRLError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]
