"""NavEnv: goal-driven visual navigation of a planar robot in an MJX world (Brax-style, one env).

Pure functions of a `State` (users vmap them): `reset(key)`, `reset_to(key, pose, goal_xy)`,
`step(state, action)`; `command(action)` maps a in [-1, 1]^2 to (v, omega). One step:
1. (v, omega) = command(action); `physics_substeps` mjx.steps with velocity targets
   (v cos yaw, v sin yaw, omega), yaw refreshed each substep (config.physics = 'closed_form',
   the default: the same substep in closed form, see `integrate`); an action with a NaN or
   inf component is executed as the stop command (zero velocity, a = (-1, 0)) and flagged in
   state.info["bad_action"] (1.0), so pose and reward stay finite and the episode still ends;
2. after every substep the footprint clearance is checked; at the first substep below
   `collision_margin` the robot is put back to the previous (clear) substep with zero
   velocity and the step is a collision — so the robot is never inside an obstacle;
3. reward r_h + r_a + r_g + r_c (+ r_s), success within goal_radius (collision wins when
   both happen), time-out after max_steps = truncation (done = 1, truncation = 1);
4. a new fisheye frame (noise from the state's key) is appended to the frame stack.
With domain randomisation on (EnvConfig.randomization, envs/randomization.py) each episode
draws its looks, camera and dynamics at reset (state.info["dr"]); off, nothing of it runs.
With `pedestrians` > 0, moving cylinders walk the world (envs/pedestrians.py, state.info["peds"]):
they move first in each step, and touching one is a collision like touching a wall.
The env does not reset itself: wrap it in `envs.wrappers.AutoReset` for training.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import mujoco
from flax import struct
from envs.mjx_import import mjx

from envs.camera import FisheyeCamera
from envs.collision import footprint_clearance, point_clearance
from envs.env_config import EnvConfig
from envs.mjcf import build_model
from envs import pedestrians, randomization
from envs.raycast import Renderer
from envs.reward import goal_state, reward, wrap_angle
from envs.sampling import EpisodeSampler
from envs.world import World, world_arrays
from envs.world_catalog import load_world
from gtrl_common import dataclass_flags
from gtrl_common.errors import GTRLError
from gtrl_jax.runtime import frame_stack


@struct.dataclass
class State:
    """Brax's State fields: pipeline_state is the mjx.Data; done, reward are float32."""
    pipeline_state: Any
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict = struct.field(default_factory=dict)
    info: dict = struct.field(default_factory=dict)


class Transition(NamedTuple):
    """What one control step produced before the observation is rendered."""
    data: Any
    pose: jax.Array
    dist: jax.Array
    omega: jax.Array
    steps: jax.Array
    success: jax.Array
    collision: jax.Array
    truncation: jax.Array
    done: jax.Array
    reward: jax.Array
    metrics: dict
    key: jax.Array
    key_noise: jax.Array
    key_reset: jax.Array
    bad_action: jax.Array   # 1.0 where the action was not finite (and was executed as a stop)
    dr: dict | None = None  # the episode's randomisation (its last command updated), if on
    peds: dict | None = None  # the pedestrians after this step, if any


class NavEnv:
    """One navigation env for a world and an EnvConfig (see the module docstring)."""

    def __init__(self, world: World, config: EnvConfig):
        if not isinstance(config, EnvConfig):
            raise GTRLError(f"config must be an EnvConfig, got {type(config).__name__}")
        self.world, self.config = load_world(world), config
        self.arrays = world_arrays(self.world)
        cfg = config
        self.mj_model, self.mjx_model, self.robot_body = build_model(
            self.world, cfg.dt / cfg.physics_substeps, (cfg.footprint_length, cfg.footprint_width))
        self.camera = FisheyeCamera(cfg.image_width, cfg.image_height, cfg.fov_deg,
                                    cfg.camera_forward, cfg.camera_height)
        self.renderer = Renderer(self.camera, self.arrays, cfg.raycaster, cfg.channels,
                                 cfg.image_noise_std, self.mjx_model, self.robot_body,
                                 cfg.randomization.camera_height, cfg.pedestrians,
                                 cfg.pedestrian_radius, cfg.pedestrian_height)
        self.sampler = EpisodeSampler(self.world, cfg)
        # by geom id, what randomization.remove_p may take out: all but the floor and the walls
        self.removable = [False] + [not p.name.startswith("wall")
                                    for p in (*self.world.boxes, *self.world.cylinders)]
        self._data0 = self._initial_data()
        self._timestep = np.float32(self.mj_model.opt.timestep)   # the MJX model's substep

    def _initial_data(self):
        mj_data = mujoco.MjData(self.mj_model)
        mujoco.mj_forward(self.mj_model, mj_data)
        return mjx.put_data(self.mj_model, mj_data, device=jax.local_devices()[0])  # (mjcf.py)

    # ------------------------------------------------------------------ sizes (Brax API)
    @property
    def observation_size(self) -> dict:
        return {"image": self.config.image_shape, "goal": (2,)}

    @property
    def action_size(self) -> int:
        return 2

    @property
    def dt(self) -> float:
        return self.config.dt

    @property
    def unwrapped(self) -> "NavEnv":
        return self

    # ------------------------------------------------------------------ public API
    def command(self, action):
        """(v, omega) for action in [-1, 1]^2 (clipped): v = (a0 + 1) / 2 v_max, omega = a1 omega_max."""
        a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        return 0.5 * (a[..., 0] + 1.0) * self.config.v_max, a[..., 1] * self.config.omega_max

    def reset(self, key) -> State:
        """A new episode: random free start pose and goal."""
        key, k_episode = jax.random.split(key)
        pose, goal = self.sampler.sample(k_episode)
        return self.reset_to(key, pose, goal)

    def check_episode(self, pose, goal_xy) -> None:
        """GTRLError unless pose (x, y, yaw) is a free start (footprint clearance at least
        collision_margin, inside the bounds) and goal (x, y) a free point inside the bounds.
        Host-side numpy: call it outside jit (`reset_to` does, for concrete arrays)."""
        pose, goal = np.asarray(pose, np.float64), np.asarray(goal_xy, np.float64)
        if pose.shape != (3,) or goal.shape != (2,):
            raise GTRLError(f"reset_to needs pose (x, y, yaw) and goal (x, y), got shapes "
                            f"{pose.shape} and {goal.shape}")
        if not (np.isfinite(pose).all() and np.isfinite(goal).all()):
            raise GTRLError(f"reset_to: pose {pose.tolist()} or goal {goal.tolist()} is not finite")
        cfg, world = self.config, self.world
        xmin, ymin, xmax, ymax = world.bounds
        clear = float(footprint_clearance(self.arrays, pose, cfg.footprint_length,
                                          cfg.footprint_width, xp=np))
        if clear < cfg.collision_margin:
            raise GTRLError(f"reset_to: the start pose {pose.round(3).tolist()} is "
                            f"{'inside an obstacle or outside' if clear <= 0 else 'too close to'} "
                            f"the walls/obstacles of world {world.name!r} (footprint clearance "
                            f"{clear:.3f} m < collision_margin {cfg.collision_margin} m); pick a "
                            f"free pose (env.reset(key) samples one)")
        if not (xmin < goal[0] < xmax and ymin < goal[1] < ymax):
            raise GTRLError(f"reset_to: the goal {goal.round(3).tolist()} lies outside world "
                            f"{world.name!r} (x {xmin}..{xmax}, y {ymin}..{ymax})")
        if float(point_clearance(self.arrays, goal[0], goal[1], xp=np)) <= 0:
            raise GTRLError(f"reset_to: the goal {goal.round(3).tolist()} lies inside an "
                            f"obstacle of world {world.name!r}")

    def reset_to(self, key, pose, goal_xy) -> State:
        """A new episode at pose (x, y, yaw) with goal (x, y). Concrete (non-traced) arrays are
        checked first (`check_episode`: a clear GTRLError for a start inside an obstacle or a
        goal outside the world); under jit nothing can be checked, so call `check_episode`
        on the host first (or use `reset`, which samples free ones)."""
        if not any(isinstance(a, jax.core.Tracer) for a in (pose, goal_xy)):
            self.check_episode(pose, goal_xy)
        pose = jnp.asarray(pose, jnp.float32).at[2].set(wrap_angle(jnp.asarray(pose, jnp.float32)[2]))
        goal = jnp.asarray(goal_xy, jnp.float32)
        dr = self.draw_randomization(key)
        peds = self.place_pedestrians(key, pose)
        key, k_noise = jax.random.split(key)
        data = self.data_at(pose)
        obs = self.observe(k_noise, pose, goal, data, look=dr, peds=peds)
        dist = jnp.linalg.norm(goal - pose[:2])
        zero = jnp.float32(0.0)
        info = {"pose": pose, "goal_xy": goal, "success": zero, "collision": zero,
                "truncation": zero, "steps": jnp.int32(0), "key": key,
                "prev_dist": dist, "prev_omega": zero, "bad_action": zero}
        if dr is not None:
            info["dr"] = dr
        if peds is not None:
            info["peds"] = peds
        metrics = {"distance": dist, "clearance": self.clearance(pose, peds, (dr or {}).get("present")),
                   "r_h": zero, "r_a": zero, "r_g": zero, "r_c": zero, "r_s": zero}
        return State(pipeline_state=data, obs=obs, reward=zero, done=zero, metrics=metrics, info=info)

    def step(self, state: State, action) -> State:
        """One control step (no auto-reset: a done state keeps stepping)."""
        tr = self.transition(state, action)
        obs = self.observe(tr.key_noise, tr.pose, state.info["goal_xy"], tr.data, state.obs["image"],
                           look=tr.dr, peds=tr.peds)
        return self.pack(state, tr, obs, tr.data, tr.pose, state.info["goal_xy"], tr.steps, tr.dist, tr.omega)

    # ------------------------------------------------------------------ building blocks
    def draw_randomization(self, key):
        """The episode's domain randomisation drawn from (a fold of) its reset key, or None
        when it is off."""
        if not self.config.randomization.enabled:
            return None
        return randomization.draw(jax.random.fold_in(key, randomization.DR_SALT), self.config,
                                  self.renderer.tables, self.removable)

    def clearance(self, pose, peds=None, present=None):
        """Footprint clearance (m) at pose (..., 3): exact distance, <= 0 when overlapping;
        with `peds` (state.info["peds"], one pose) to the pedestrians too; `present`: the
        episode's primitives (domain randomisation may remove some), None = all."""
        cfg = self.config
        clear = footprint_clearance(self.arrays, pose, cfg.footprint_length, cfg.footprint_width,
                                    present=present)
        if peds is None:
            return clear
        return jnp.minimum(clear, pedestrians.footprint_clearance(
            peds["xy"], pose, cfg.footprint_length, cfg.footprint_width, cfg.pedestrian_radius))

    def place_pedestrians(self, key, pose):
        """The episode's pedestrians placed from (a fold of) its reset key, or None."""
        if not self.config.pedestrians:
            return None
        return pedestrians.place(jax.random.fold_in(key, pedestrians.PED_SALT), self.sampler,
                                 self.arrays, self.config, pose[:2])

    def data_at(self, pose, data=None, where=True):
        """mjx.Data at rest at pose (where `where` holds; `data` elsewhere).

        Only the state variables qpos/qvel/ctrl/time are set — derived fields (xpos, ...) are
        those of the last mjx.step (or of the model's reference pose) and refresh at the next
        one (physics='mjx'; the closed form never refreshes them, and nothing reads the robot's:
        the casters exclude its body); the world's geoms are static, so their poses in it are
        always valid."""
        base = self._data0 if data is None else data
        z = jnp.zeros(3, jnp.float32)
        pick = lambda new, old: jnp.where(where, new, old)
        return base.replace(qpos=pick(pose, base.qpos), qvel=pick(z, base.qvel),
                            ctrl=pick(z, base.ctrl), time=pick(jnp.float32(0.0), base.time))

    def observe(self, key, pose, goal, data, prev_image=None, first=None, look=None, peds=None):
        """obs dict at pose: the new frame stacked onto prev_image (or repeated if none/first);
        `look` is the episode's randomisation (state.info.get("dr")), `peds` its pedestrians."""
        cfg = self.config
        moving = None if peds is None else (peds["xy"], pedestrians.shading_rows(peds["xy"], cfg))
        frame = self.renderer.render(pose, key, data, look, moving)
        repeated = frame_stack.first_stack(frame, cfg.frames, jnp)
        if prev_image is None:
            image = repeated
        else:
            if look is not None and cfg.randomization.frame_drop_p > 0:  # the camera repeats a frame
                dropped, _ = randomization.step_coins(key, cfg)
                frame = jnp.where(dropped, frame_stack.newest(prev_image, cfg.channels), frame)
            image = frame_stack.push(prev_image, frame, cfg.channels, jnp)
            if first is not None:
                image = jnp.where(first, repeated, image)
        return {"image": image, "goal": goal_state(pose, goal, cfg.lambda_goal)}

    def integrate(self, data, ctrl):
        """One physics substep with joint velocity targets `ctrl` (3,).

        'mjx': mjx.step. 'closed_form': what that step does to this model's state variables,
        without tracing MuJoCo's pipeline (~4 s of XLA compile per substep program on a CPU):
        the velocity servos are deadbeat (kv = inertia / timestep, diagonal mass matrix, no
        gravity, contacts or damping; envs/mjcf.py), so semi-implicit Euler sets qvel to the
        target and advances qpos by timestep * qvel. Equal to mjx.step up to float32 rounding
        (tests/test_env.py); derived fields (xpos, ...) keep their last values, as after
        `data_at` (only the casters' static world geoms are read from them)."""
        if self.config.physics == "mjx":
            return mjx.step(self.mjx_model, data.replace(ctrl=ctrl))
        h = self._timestep
        return data.replace(qpos=data.qpos + h * ctrl, qvel=ctrl, ctrl=ctrl, time=data.time + h)

    def physics(self, data, v, omega, peds=None, present=None):
        """physics_substeps substeps (`integrate`), stopping at the last clear one. -> (data, collided, clearance).

        A halted robot keeps its last clear qpos with qvel = 0 (its derived fields are not
        refreshed; see `data_at`). With `peds` (already
        moved this step) a pedestrian that walked into the robot is a collision at once."""
        cfg = self.config
        zero3 = jnp.zeros(3, jnp.float32)

        def substep(carry, _):
            d, stopped, clear = carry
            yaw = d.qpos[2]
            ctrl = jnp.stack([v * jnp.cos(yaw), v * jnp.sin(yaw), omega]).astype(jnp.float32)
            nd = self.integrate(d, ctrl)
            new_clear = self.clearance(nd.qpos, peds, present)
            hit = ~stopped & (new_clear < cfg.collision_margin)
            halt = stopped | hit
            # halted: keep the last clear pose at rest (state variables only, see data_at)
            d = nd.replace(qpos=jnp.where(halt, d.qpos, nd.qpos), qvel=jnp.where(halt, zero3, nd.qvel),
                           time=jnp.where(halt, d.time, nd.time))
            return (d, halt, jnp.where(halt, clear, new_clear)), None

        clear0 = self.clearance(data.qpos, peds, present)
        stopped0 = jnp.bool_(False) if peds is None else clear0 < cfg.collision_margin
        init = (data, stopped0, clear0)
        # unrolled: a short device-side while loop would sync with the host every substep on GPU
        (data, collided, clear), _ = jax.lax.scan(substep, init, None, length=cfg.physics_substeps,
                                                  unroll=True)
        return data, collided, clear

    def transition(self, state: State, action) -> Transition:
        """Physics, flags and reward of one step; the observation is left to the caller."""
        cfg, info = self.config, state.info
        key, k_noise, k_reset = jax.random.split(info["key"], 3)
        action, bad_action = stop_if_not_finite(action)
        dr = info.get("dr")
        if dr is None:
            v, omega = self.command(action)
        else:                               # the episode's dynamics: scales and latency
            action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
            _, late = randomization.step_coins(k_noise, cfg)
            v, omega = self.command(jnp.where(late, dr["prev_action"], action))
            v, omega = v * dr["v_scale"], omega * dr["omega_scale"]
            dr = {**dr, "prev_action": action}
        peds = info.get("peds")
        if peds is not None:                # pedestrians move first, then the robot
            peds = pedestrians.walk(jax.random.fold_in(k_noise, pedestrians.PED_SALT), peds,
                                    self.sampler, self.arrays, cfg, state.pipeline_state.qpos[:2])
        data, collision, clear = self.physics(state.pipeline_state, v, omega, peds,
                                              (dr or {}).get("present"))
        q = data.qpos
        pose = jnp.stack([q[0], q[1], wrap_angle(q[2])])
        dist = jnp.linalg.norm(info["goal_xy"] - pose[:2])
        success = (dist <= cfg.goal_radius) & ~collision
        steps = info["steps"] + 1
        truncation = (steps >= cfg.max_steps) & ~success & ~collision
        r, terms = reward(info["prev_dist"], dist, v, omega, info["prev_omega"], success, collision, cfg)
        f = lambda b: b.astype(jnp.float32)
        metrics = {"distance": dist, "clearance": clear, **terms}
        return Transition(data=data, pose=pose, dist=dist, omega=omega, steps=steps,
                          success=f(success), collision=f(collision), truncation=f(truncation),
                          done=f(success | collision | truncation), reward=r, metrics=metrics,
                          key=key, key_noise=k_noise, key_reset=k_reset,
                          bad_action=f(bad_action), dr=dr, peds=peds)

    def pack(self, state, tr: Transition, obs, data, pose, goal, steps, prev_dist, prev_omega) -> State:
        """The next State: flags and reward from the transition, pose/goal/obs as given."""
        info = {**state.info, "pose": pose, "goal_xy": goal, "success": tr.success,
                "collision": tr.collision, "truncation": tr.truncation, "steps": steps,
                "key": tr.key, "prev_dist": prev_dist, "prev_omega": prev_omega,
                "bad_action": tr.bad_action}
        if tr.dr is not None:
            info["dr"] = tr.dr
        if tr.peds is not None:
            info["peds"] = tr.peds
        return state.replace(pipeline_state=data, obs=obs, reward=tr.reward, done=tr.done,
                             metrics={**state.metrics, **tr.metrics}, info=info)


# The action of zero velocity: v = (a0 + 1) / 2 v_max = 0, omega = a1 omega_max = 0.
STOP_ACTION = (-1.0, 0.0)


def stop_if_not_finite(action):
    """(action, bad): an action with a NaN or inf component becomes STOP_ACTION (traced:
    jnp.where, no Python branch), so the state never leaves the valid space; `bad` says so."""
    a = jnp.asarray(action, jnp.float32)
    bad = ~jnp.all(jnp.isfinite(a), axis=-1)
    return jnp.where(bad[..., None], jnp.asarray(STOP_ACTION, jnp.float32), a), bad


def make_env(world: "str | World" = "lab", config: EnvConfig | None = None, **overrides) -> NavEnv:
    """NavEnv for a world name/path/World; `overrides` replace EnvConfig fields by name."""
    config = dataclass_flags.replace(config or EnvConfig(), **overrides) if overrides else (config or EnvConfig())
    return NavEnv(world, config)


__all__ = ["NavEnv", "State", "Transition", "make_env", "STOP_ACTION", "stop_if_not_finite"]
