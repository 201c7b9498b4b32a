"""Gymnasium adapter: the navigation world as a `gymnasium.Env` and a `gymnasium.vector.VectorEnv`.

Gymnasium is an optional extra (`pip install gymnasium`); this module is the only place that
imports it. Two classes, both registered on import (`gymnasium.make` / `gymnasium.make_vec`):

    import gymnasium, envs.gym                      # importing envs.gym registers "GTRL/Nav-v0"
    env = gymnasium.make("GTRL/Nav-v0", world="lab", image_width=80, image_height=60)
    obs, info = env.reset(seed=0)                   # obs = {"image": uint8 (H, W, C*K), "goal": f32 (2,)}
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

    from envs.gym import NavGymEnv, NavVectorEnv
    env = NavGymEnv("open_room", max_episode_steps=100)   # any EnvConfig field as a keyword too
    obs, info = env.reset(options={"pose": (0.0, 0.0, 0.0), "goal": (2.0, 1.0)})  # fixed episode
    venv = NavVectorEnv(64, "lab")                  # or gymnasium.make_vec("GTRL/Nav-v0", num_envs=64)

Semantics (both classes):
- action in [-1, 1]^2: v = (a0 + 1) / 2 * v_max (so a0 = -1 stands still), omega = a1 * omega_max;
  actions outside the box are clipped by the env.
- terminated = goal reached (info["success"], also as info["is_success"], the key SB3's logger
  and EvalCallback read) or collision (info["collision"]); truncated = time-out after
  max_episode_steps (never both: the env only times out a step that neither succeeded nor
  collided). Bootstrap through `truncated`, not through `terminated`.
- One episode-length setting, `max_episode_steps` (default EnvConfig.max_steps = 200, which the
  spec registers): `gymnasium.make(ENV_ID, max_episode_steps=50)` -- there gymnasium's TimeLimit
  ends the episodes and the env sets no limit of its own, so the limit is never stacked --
  `gymnasium.make_vec(ENV_ID, num_envs=8, max_episode_steps=50)`, `NavGymEnv(max_episode_steps=50)`
  and `NavVectorEnv(8, max_episode_steps=50)` (in the last two the env's own time-out; the
  EnvConfig field `max_steps` is the same setting, and the two must agree where both are given).
  gymnasium.make/make_vec refuse `max_steps` (and a config with a non-default one): it would
  disagree with the spec's TimeLimit. (Gymnasium's TimeLimit also flags `truncated` on a last
  step that reached the goal or collided; `make(..., max_episode_steps=-1)`: no limit at all.)
- Seeding follows Gymnasium: `reset(seed=s)` re-seeds `np_random`, from which the jax PRNG key
  of the episode (start, goal, pixel noise of every frame) is drawn, so the same seed replays
  the same episode for the same actions.
- NavGymEnv.step after the episode ended raises `gymnasium.error.ResetNeeded` (the raw NavEnv
  would keep stepping a finished episode; raising makes a forgotten reset loud).
- NavVectorEnv auto-resets in the same step (`AutoresetMode.SAME_STEP`): the observation of a
  finished env is already the first one of its new episode; reward/terminated/truncated belong
  to the step that ended the old one, whose last observation and info are in
  info["final_obs"] / info["final_info"] (Gymnasium 1.x layout, masks "_final_obs", "_final_info").

Compiled functions are shared: every adapter of an equal (world, config) uses one NavEnv and
one set of jitted reset/step functions, so N NavGymEnv copies (SB3's DummyVecEnv, gymnasium's
SyncVectorEnv) compile once, not N times. Prefer NavVectorEnv for many envs: one jitted vmap
step instead of N Python-level steps.

Stable-Baselines3 (the `sb3` extra; examples/sb3_sac.py): envs.sb3.NavSB3VecEnv is an SB3
VecEnv around NavVectorEnv (one jitted step for all envs); gymnasium.make / make_vec_env with
NavGymEnv works too (one Python-level step per env):

    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import VecMonitor
    from envs.sb3 import NavSB3VecEnv
    venv = VecMonitor(NavSB3VecEnv(4, "open_room", image_width=64, image_height=48))
    model = SAC("MultiInputPolicy", venv, buffer_size=20_000, verbose=1)   # Dict obs -> MultiInputPolicy
    model.learn(100_000)

The "image" entry is a uint8 Box(0, 255) of shape (H, W, C*K), frames stacked newest last, so
SB3 treats it as an image (its CombinedExtractor puts a NatureCNN on it, over all K frames).
NatureCNN needs H, W >= 36 (smaller cameras fail in SB3 with "Kernel size can't be greater
than actual input size"), and SB3 guesses the channel axis from the smallest dimension, so H
and W must exceed C*K (12 for 4 RGB frames). Where SB3 is imported, a camera that breaks
either rule gets one SmallImageWarning (`warnings.filterwarnings("ignore",
category=SmallImageWarning)` once a custom extractor handles it); the fixes: a camera of at
least 36 px a side (64x48 trains well), or `policy_kwargs=dict(features_extractor_class=
envs.sb3.SmallImageExtractor)`. The replay buffer stores obs and next_obs: 20 k transitions of
64x48x12 are about 1.5 GB.
"""
from __future__ import annotations

import collections
import functools
import sys
import warnings

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from envs import EnvConfig, NavEnv, State, World, footprint_clearance, make_env
from envs.wrappers import batched_autoreset_step, final_observation
from gtrl_common.errors import GTRLError
from gtrl_jax.runtime import frame_stack

ENV_ID = "GTRL/Nav-v0"
_OPTION_KEYS = ("pose", "goal")
# EnvConfig.max_steps under gymnasium.make, whose TimeLimit ends the episodes: the env's int32
# step counter never reaches it, so the env adds no limit of its own
_NO_LIMIT = 2 ** 31 - 1
# SB3's NatureCNN (8x8 stride 4, 4x4 stride 2, 3x3 stride 1 convolutions) needs 36 px a side
NATURE_CNN_MIN_SIDE = 36


class SmallImageWarning(UserWarning):
    """The camera is too small (or too narrow against its channels) for SB3's default image extractor."""


_WARNED_SHAPES: set[tuple[int, int, int]] = set()


# ----------------------------------------------------------------------------- shared pieces

class _Compiled:
    """One NavEnv and its lazily compiled jitted functions."""

    def __init__(self, env: NavEnv):
        self.env = env
        self.reset = jax.jit(env.reset)
        self.reset_to = jax.jit(env.reset_to)
        self.step = jax.jit(env.step)
        self.vreset = jax.jit(jax.vmap(env.reset))
        self.vreset_to = jax.jit(jax.vmap(env.reset_to))
        self.vstep = jax.jit(functools.partial(_vector_step, env), static_argnames="with_final")


_CACHE: "collections.OrderedDict[tuple, _Compiled]" = collections.OrderedDict()
_CACHE_SIZE = 8


def _compiled(world, config, overrides: dict) -> _Compiled:
    """The shared _Compiled of make_env(world, config, **overrides).

    NavEnv is stateless (pure functions of a State), so equal (World, EnvConfig) pairs -- both
    frozen dataclasses -- can share one env and its compilations. The env is built first
    (cheap next to compiling) so make_env alone decides how world names and overrides resolve."""
    env = make_env(world, config, **overrides)
    key = (env.world, env.config)
    if key in _CACHE:
        _CACHE.move_to_end(key)
    else:
        _CACHE[key] = _Compiled(env)
        if len(_CACHE) > _CACHE_SIZE:      # least recently used out: its compilations are freed
            _CACHE.popitem(last=False)
    return _CACHE[key]


def _spaces(cfg: EnvConfig) -> tuple[spaces.Dict, spaces.Box]:
    """(observation_space, action_space) of one env."""
    image = spaces.Box(0, 255, cfg.image_shape, np.uint8)
    goal = spaces.Box(np.array([0.0, -1.0], np.float32), np.array([1.0, 1.0], np.float32), dtype=np.float32)
    return spaces.Dict({"image": image, "goal": goal}), spaces.Box(-1.0, 1.0, (2,), np.float32)


def _metadata(cls_metadata: dict, cfg: EnvConfig) -> dict:
    """The class metadata with render_fps = 1 / dt of this config."""
    return {**cls_metadata, "render_fps": max(1, round(1.0 / cfg.dt))}


def _episode_overrides(overrides: dict, max_episode_steps: int | None) -> dict:
    """overrides with max_steps = max_episode_steps (one setting under two names; they must agree)."""
    if max_episode_steps is None:
        return overrides
    if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer)) \
            or max_episode_steps < 1:
        raise GTRLError(f"max_episode_steps must be an integer >= 1, got {max_episode_steps!r}")
    steps = overrides.get("max_steps", max_episode_steps)
    if steps != max_episode_steps:
        raise GTRLError(f"max_steps={steps!r} and max_episode_steps={max_episode_steps!r} are the same "
                        "setting, the episode length (gymnasium.make_vec passes the registered "
                        f"max_episode_steps unless given one): pass only max_episode_steps={steps!r}")
    return {**overrides, "max_steps": int(max_episode_steps)}


def sb3_image_problems(cfg: EnvConfig) -> list[str]:
    """Why SB3's default extractor cannot take this camera's image ([] when it can)."""
    h, w, c = cfg.image_shape
    problems = []
    if min(h, w) < NATURE_CNN_MIN_SIDE:
        problems.append(f"its NatureCNN needs image_width and image_height >= {NATURE_CNN_MIN_SIDE} "
                        f"(it fails with \"Kernel size can't be greater than actual input size\")")
    if h <= min(w, c):
        problems.append(f"it guesses the channel axis from the smallest dimension and takes an image of "
                        f"height {h} <= {c} channels (channels x frames) for channel-first")
    return problems


def _user_stacklevel() -> int:
    """warnings.warn's stacklevel of the first caller outside this adapter, gymnasium and SB3
    (gymnasium.make, SB3's make_vec_env), so that the warning names the user's line."""
    frame, level = sys._getframe(1), 1
    while frame is not None and frame.f_globals.get("__name__", "").split(".")[0] in _LIBRARIES:
        frame, level = frame.f_back, level + 1
    return level


_LIBRARIES = {"envs", "gymnasium", "stable_baselines3"}


def warn_small_image(cfg: EnvConfig) -> None:
    """One SmallImageWarning per camera shape and process if SB3's default extractor can't take it."""
    shape = cfg.image_shape
    problems = sb3_image_problems(cfg)
    if not problems or shape in _WARNED_SHAPES:
        return
    _WARNED_SHAPES.add(shape)
    warnings.warn(
        f"camera {cfg.image_width}x{cfg.image_height} ({shape[2]} channels): Stable-Baselines3's default "
        f"image extractor (CombinedExtractor of 'MultiInputPolicy') cannot take it: {'; '.join(problems)}. "
        f"Use a camera of at least {NATURE_CNN_MIN_SIDE} px a side and taller than its channels (e.g. "
        "image_width=64, image_height=48), or policy_kwargs=dict(features_extractor_class="
        "envs.sb3.SmallImageExtractor) (filter SmallImageWarning then)",
        SmallImageWarning, stacklevel=_user_stacklevel())


def _maybe_warn_for_sb3(cfg: EnvConfig) -> None:
    """warn_small_image, where SB3 is imported (the only library whose default extractor has the limit)."""
    if "stable_baselines3" in sys.modules:
        warn_small_image(cfg)


@jax.jit
def _keys_from_bits(bits):
    """jax PRNG keys (n,) from (n, 2) uint32: 64 bits each (jax.random.key alone keeps 32 without x64)."""
    return jax.vmap(lambda b: jax.random.fold_in(jax.random.key(b[0]), b[1]))(bits)


def _episode_keys(rngs: list[np.random.Generator]) -> jax.Array:
    """One episode key per generator, in one jitted call (cheap for thousands of envs)."""
    bits = np.stack([rng.integers(0, 2 ** 32, size=2, dtype=np.uint64) for rng in rngs]).astype(np.uint32)
    return _keys_from_bits(bits)


def _host_obs(obs: dict) -> dict:
    """obs as fresh, writable numpy arrays; the goal clipped into its Box against float rounding."""
    return {"image": np.array(obs["image"], np.uint8),
            "goal": np.clip(np.array(obs["goal"], np.float32), [0.0, -1.0], [1.0, 1.0]).astype(np.float32)}


def _newest_frame(image: np.ndarray, channels: int) -> np.ndarray:
    """The newest frame of a (..., H, W, C*K) stack as uint8 (..., H, W, 3) (grey repeated)."""
    frame = np.array(frame_stack.newest(image, channels), np.uint8)
    return np.repeat(frame, 3, axis=-1) if channels == 1 else frame


def _render_frames(gym_env):
    """The newest camera frame(s) of a NavGymEnv / NavVectorEnv for render() (None without a
    render_mode, with gymnasium's warning); ResetNeeded before the first reset."""
    if gym_env.render_mode is None:
        gymnasium.logger.warn("render() called without a render_mode; use render_mode='rgb_array'")
        return None
    if gym_env.state is None:
        raise ResetNeeded("call reset() before render()")
    return _newest_frame(np.asarray(gym_env.state.obs["image"]), gym_env.env.config.channels)


def _parse_options(options: dict | None, env: NavEnv, batch: int | None = None):
    """(pose, goal) float32 arrays from reset options, or None for a random episode.

    Unlike NavEnv.reset_to (which trusts its input), the pose is checked: a footprint
    clearance below collision_margin would start the episode in collision, and a goal
    outside the world's bounds can never be reached. `batch` = number of envs (vector env):
    poses (3,) or (batch, 3), goals (2,) or (batch, 2)."""
    if not options:
        return None
    unknown = sorted(set(options) - set(_OPTION_KEYS))
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; valid: {list(_OPTION_KEYS)}")
    if set(options) != set(_OPTION_KEYS):
        raise ValueError("reset options need both 'pose' (x, y, yaw) and 'goal' (x, y), "
                         f"got only {sorted(options)}")
    arrays = []
    for name, n in (("pose", 3), ("goal", 2)):
        a = np.asarray(options[name], np.float32)
        shape = (n,) if batch is None else (batch, n)
        if a.shape not in {(n,), shape}:
            raise ValueError(f"reset option {name!r} must have shape {shape}, got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"reset option {name!r} must be finite, got {a}")
        arrays.append(a if batch is None else np.broadcast_to(a, shape).copy())
    pose, goal = arrays
    cfg = env.config
    clear = footprint_clearance(env.arrays, pose.astype(np.float64), cfg.footprint_length,
                                cfg.footprint_width, xp=np)
    if (np.asarray(clear) < cfg.collision_margin).any():
        raise ValueError(f"reset option 'pose' {pose.tolist()} leaves the footprint a clearance of "
                         f"{np.round(clear, 3).tolist()} m < collision_margin = {cfg.collision_margin} m "
                         f"(overlaps an obstacle or a bound, or starts in collision)")
    xmin, ymin, xmax, ymax = env.world.bounds
    outside = (goal[..., 0] < xmin) | (goal[..., 0] > xmax) | (goal[..., 1] < ymin) | (goal[..., 1] > ymax)
    if outside.any():
        raise ValueError(f"reset option 'goal' {goal.tolist()} lies outside the world bounds "
                         f"{env.world.bounds}")
    return jnp.asarray(pose), jnp.asarray(goal)


def _check_actions(action, shape: tuple[int, ...]) -> jax.Array:
    """The action(s) as a float32 jax array of `shape`; non-finite values raise (clipping can't fix NaN)."""
    a = np.asarray(action, np.float32)
    if a.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"action must be finite, got {a}")
    return jnp.asarray(a)


# ----------------------------------------------------------------------------- single env

class NavGymEnv(gymnasium.Env):
    """One NavEnv behind Gymnasium's Env API (see the module docstring).

    `NavGymEnv(world="lab", config=None, render_mode=None, seed=None, max_episode_steps=None,
    **env_overrides)`: world = name/path/World; env_overrides = EnvConfig fields;
    max_episode_steps = the episode length (= EnvConfig.max_steps; None: the config's); `seed`
    seeds np_random and the action space so that even the first unseeded reset() is
    reproducible. Attributes: `env` (the NavEnv), `state` (the current jax State, None before
    reset)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, world: "str | World" = "lab", config: EnvConfig | None = None,
                 render_mode: str | None = None, seed: int | None = None,
                 max_episode_steps: int | None = None, **env_overrides):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        self._fns = _compiled(world, config, _episode_overrides(env_overrides, max_episode_steps))
        self.env: NavEnv = self._fns.env
        _maybe_warn_for_sb3(self.env.config)
        self.metadata = _metadata(type(self).metadata, self.env.config)
        self.render_mode = render_mode
        self.observation_space, self.action_space = _spaces(self.env.config)
        self.state: State | None = None
        self._done = False
        if seed is not None:
            self._np_random, self._np_random_seed = seeding.np_random(seed)
            self.action_space.seed(seed)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode: random, or options={"pose": (x, y, yaw), "goal": (x, y)}. -> (obs, info)."""
        super().reset(seed=seed)
        episode = _parse_options(options, self.env)      # before drawing: bad options leave np_random
        key = _episode_keys([self.np_random])[0]
        self.state = self._fns.reset(key) if episode is None else self._fns.reset_to(key, *episode)
        self._done = False
        obs, info, _ = self._unpack(self.state)
        return obs, info

    def step(self, action):
        """One control step. -> (obs, reward, terminated, truncated, info)."""
        if self.state is None:
            raise ResetNeeded("call reset() before step()")
        if self._done:
            raise ResetNeeded("the episode has ended (terminated or truncated): call reset() "
                              "before step() again")
        self.state = self._fns.step(self.state, _check_actions(action, (2,)))
        obs, info, h = self._unpack(self.state)
        terminated = bool(info["success"] or info["collision"])
        truncated = bool(h["truncation"] > 0)
        self._done = terminated or truncated
        return obs, float(h["reward"]), terminated, truncated, info

    def _unpack(self, state: State):
        """(obs, info, raw host arrays) of a State, in one device-to-host transfer."""
        h = jax.device_get({"obs": state.obs, "reward": state.reward, "metrics": state.metrics,
                            **{k: state.info[k] for k in ("pose", "goal_xy", "steps", "success",
                                                          "collision", "truncation")}})
        info = {"pose": np.array(h["pose"], np.float32), "goal_xy": np.array(h["goal_xy"], np.float32),
                "steps": int(h["steps"]), "success": bool(h["success"] > 0),
                "is_success": bool(h["success"] > 0), "collision": bool(h["collision"] > 0),
                **{k: float(v) for k, v in h["metrics"].items()}}   # distance, clearance, r_*
        return _host_obs(h["obs"]), info, h

    def render(self):
        """The newest camera frame, uint8 (H, W, 3), for render_mode="rgb_array" (None otherwise)."""
        return _render_frames(self)

    def close(self):
        """Drop the episode state (the shared compiled functions stay cached for other instances)."""
        self.state = None
        self._done = False


# ----------------------------------------------------------------------------- vector env

def _vector_step(env: NavEnv, states: State, actions, with_final: bool):
    """Batched AutoReset step -> (new states, what the host needs, final observations or None).

    The final observation of an ended episode is rendered only when some env ended this step
    (lax.cond on a scalar predicate really branches), with the same noise key as the frame the
    single env would have shown, so it equals NavGymEnv's last observation of that episode."""
    new, tr, final = batched_autoreset_step(env, states, actions)
    out = {
        "reward": tr.reward, "terminated": (tr.success + tr.collision) > 0, "truncated": tr.truncation > 0,
        "success": tr.success > 0, "collision": tr.collision > 0, "metrics": tr.metrics,
        "final_pose": tr.pose, "final_goal_xy": states.info["goal_xy"], "final_steps": tr.steps,
        # the current episode's distance (a new one's start-goal distance where an env reset)
        "distance": jnp.linalg.norm(new.info["goal_xy"] - new.info["pose"][:, :2], axis=-1),
    }
    final_obs = None
    if with_final:
        render = jax.vmap(lambda f: final_observation(env, f))
        final_obs = jax.lax.cond(jnp.any(tr.done > 0), render,
                                 lambda f: jax.tree_util.tree_map(jnp.zeros_like, new.obs), final)
    return new, out, final_obs


class NavVectorEnv(VectorEnv):
    """num_envs NavEnvs in one jitted vmap with AutoReset (see the module docstring).

    `NavVectorEnv(num_envs, world="lab", config=None, render_mode=None, seed=None,
    final_obs=True, max_episode_steps=None, **env_overrides)`. final_obs=False skips rendering
    the ended episodes' last observations (info then has "final_info" but no "final_obs");
    max_episode_steps as in NavGymEnv (gymnasium.make_vec passes the spec's). Seeding matches
    gymnasium's SyncVectorEnv: reset(seed=s) gives env i the episode NavGymEnv.reset(seed=s + i)
    gives (a list of seeds is taken as is); later episodes come from each env's jax key."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5, "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, world: "str | World" = "lab", config: EnvConfig | None = None,
                 render_mode: str | None = None, seed: int | None = None, final_obs: bool = True,
                 max_episode_steps: int | None = None, **env_overrides):
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        self._fns = _compiled(world, config, _episode_overrides(env_overrides, max_episode_steps))
        self.env: NavEnv = self._fns.env
        _maybe_warn_for_sb3(self.env.config)
        self.num_envs, self.render_mode, self.final_obs = num_envs, render_mode, bool(final_obs)
        self.metadata = _metadata(type(self).metadata, self.env.config)
        self.single_observation_space, self.single_action_space = _spaces(self.env.config)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.state: State | None = None
        self._rngs: list[np.random.Generator] | None = None
        if seed is not None:
            self._seed(seed)
            self.action_space.seed(seed)

    def _seed(self, seed) -> None:
        """One np_random per env, as SyncVectorEnv seeds its envs (int s -> s + i)."""
        if isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = [int(s) for s in seed]
        if len(seeds) != self.num_envs:
            raise ValueError(f"reset(seed=...) needs {self.num_envs} seeds, got {len(seeds)}")
        self._rngs = [seeding.np_random(s)[0] for s in seeds]
        self._np_random, self._np_random_seed = seeding.np_random(seeds[0])

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Start num_envs episodes (random, or options with batched/broadcast "pose"/"goal")."""
        if seed is not None:
            self._seed(seed)
        elif self._rngs is None:   # unseeded: fresh entropy, one generator per env
            self._rngs = [seeding.np_random()[0] for _ in range(self.num_envs)]
        episode = _parse_options(options, self.env, batch=self.num_envs)
        keys = _episode_keys(self._rngs)
        self.state = self._fns.vreset(keys) if episode is None else self._fns.vreset_to(keys, *episode)
        h = jax.device_get({"obs": self.state.obs, "pose": self.state.info["pose"],
                            "goal_xy": self.state.info["goal_xy"], "steps": self.state.info["steps"],
                            "metrics": self.state.metrics})
        zeros = np.zeros(self.num_envs, bool)
        info = self._info(h["pose"], h["goal_xy"], h["steps"], h["metrics"]["distance"], zeros, zeros,
                          {k: v for k, v in h["metrics"].items() if k.startswith("r_")})
        return _host_obs(h["obs"]), info

    def step(self, actions):
        """Step every env; finished ones restart at once.

        -> batched (obs, reward float64, terminated bool, truncated bool, info)."""
        if self.state is None:
            raise ResetNeeded("call reset() before step()")
        a = _check_actions(actions, (self.num_envs, 2))
        self.state, out, final_obs = self._fns.vstep(self.state, a, with_final=self.final_obs)
        h = jax.device_get({"obs": self.state.obs, "pose": self.state.info["pose"],
                            "goal_xy": self.state.info["goal_xy"], "steps": self.state.info["steps"],
                            **out})
        terms = {k: v for k, v in h["metrics"].items() if k.startswith("r_")}
        info = self._info(h["pose"], h["goal_xy"], h["steps"], h["distance"], h["success"],
                          h["collision"], terms)
        done = h["terminated"] | h["truncated"]
        if done.any():
            self._add_final(info, h, done, final_obs)
        return (_host_obs(h["obs"]), np.asarray(h["reward"], np.float64), np.array(h["terminated"], bool),
                np.array(h["truncated"], bool), info)

    def _info(self, pose, goal_xy, steps, distance, success, collision, terms) -> dict:
        """Batched info with Gymnasium's "_key" masks (every env reports every key)."""
        info = {"pose": np.array(pose, np.float32), "goal_xy": np.array(goal_xy, np.float32),
                "steps": np.array(steps, np.int32), "distance": np.array(distance, np.float32),
                "success": np.array(success, bool), "is_success": np.array(success, bool),
                "collision": np.array(collision, bool),
                **{k: np.array(v, np.float32) for k, v in terms.items()}}
        for k in list(info):
            info[f"_{k}"] = np.ones(self.num_envs, bool)
        return info

    def _add_final(self, info: dict, h: dict, done: np.ndarray, final_obs) -> None:
        """info["final_info"] (and "final_obs", rendered on device) for the envs that just finished."""
        m = h["metrics"]
        final = {"pose": h["final_pose"], "goal_xy": h["final_goal_xy"], "steps": h["final_steps"],
                 "success": h["success"], "is_success": h["success"], "collision": h["collision"], **m}
        final_info = {}
        for k, v in final.items():
            v = np.array(v)
            final_info[k] = np.where(done.reshape(done.shape + (1,) * (v.ndim - 1)), v, np.zeros_like(v))
            final_info[f"_{k}"] = done.copy()
        info["final_info"], info["_final_info"] = final_info, done.copy()
        if final_obs is not None:
            fo = _host_obs(jax.device_get(final_obs))
            objs = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                objs[i] = {"image": fo["image"][i].copy(), "goal": fo["goal"][i].copy()}
            info["final_obs"], info["_final_obs"] = objs, done.copy()

    def render(self):
        """The newest camera frame of every env: a tuple of uint8 (H, W, 3), for render_mode="rgb_array"."""
        frames = _render_frames(self)
        return None if frames is None else tuple(frames)

    def close_extras(self, **kwargs):
        """Drop the batched state (the compiled functions stay cached)."""
        self.state = None


def _make_under_time_limit(**kwargs) -> NavGymEnv:
    """gymnasium.make's entry point: a NavGymEnv without a limit of its own, because make wraps it
    in TimeLimit(max_episode_steps) (the spec's, or make's argument), the one episode length."""
    if "max_steps" in kwargs or "max_episode_steps" in kwargs:
        name = "max_steps" if "max_steps" in kwargs else "max_episode_steps"
        raise GTRLError(f"gymnasium.make({ENV_ID!r}, {name}={kwargs[name]!r}): the episode length is "
                        f"gymnasium.make's own max_episode_steps argument (its TimeLimit), pass "
                        f"max_episode_steps={kwargs[name]!r} to make itself")
    config = kwargs.get("config")
    if config is not None and config.max_steps != EnvConfig.max_steps:
        raise GTRLError(f"gymnasium.make({ENV_ID!r}, config=...) with config.max_steps={config.max_steps}: "
                        f"the episode length is make's max_episode_steps argument (its TimeLimit); pass "
                        f"max_episode_steps={config.max_steps} and a config with the default max_steps "
                        f"({EnvConfig.max_steps}), or build NavGymEnv(config=...) directly")
    return NavGymEnv(**kwargs, max_steps=_NO_LIMIT)


# gymnasium.make reads render modes from the entry point's metadata
_make_under_time_limit.metadata = NavGymEnv.metadata


def _register() -> None:
    """Register GTRL/Nav-v0 (single and vector entry points, episode length) once per process."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="envs.gym:_make_under_time_limit",
                           vector_entry_point="envs.gym:NavVectorEnv",
                           max_episode_steps=EnvConfig.max_steps)


_register()

__all__ = ["ENV_ID", "NATURE_CNN_MIN_SIDE", "NavGymEnv", "NavVectorEnv", "SmallImageWarning",
           "sb3_image_problems", "warn_small_image"]
