"""A privileged scripted expert: grid cost-to-go planner + pure pursuit + a one-step safety filter.

It sees the true pose and the world (the learner only sees images and the goal state) and
outputs the env's NORMALISED action a in [-1, 1]^2, inverting `NavEnv.command` (the same
mapping RL uses; the reference collector's 2π ω scale is not copied).

1. Planning (once per goal, `field`): the world is rasterised on the host into a per-cell
   traversal cost: 1 in open space, rising by up to `wall_weight` as the cell centre's clearance
   falls below `footprint circumradius + margin + wall_distance` (keeps paths centred where the
   robot can turn in place), and `blocked_cost` where the centre is within half the footprint
   width + margin of an obstacle (no heading fits). Nothing is infinite, so a robot that starts
   close to a wall still gets a gradient out. The cost-to-go to the goal cell is then computed
   on device by synchronous 8-neighbour Bellman-Ford relaxation in a `lax.while_loop` (stops when
   nothing changes, at most `max_iterations`): jit- and vmap-able, one field per episode.
2. Tracking (`action`): from the robot's cell, follow the steepest descent of the field for
   `lookahead` metres to a carrot point (the goal itself once it is nearer); pure pursuit turns
   towards it, ω = clip(turn_gain · α, ±ω_max), and v = v_max · max(cos α, 0)^2, zero when
   |α| > stop_angle (turn in place).
3. Safety filter: the nominal command and a lattice of alternatives are simulated for one env
   step with the env's exact kinematics (the velocity servos are deadbeat, see envs/mjcf.py) and
   footprint clearance; if the nominal one would come closer than `safety_margin` to an
   obstacle, the safe candidate with the lowest cost-to-go at its end pose is taken.
   Pedestrians (EnvConfig.pedestrians) count with a one-step look-ahead: each one is assumed
   to walk on towards its waypoint at its speed for the step, and the clearance to it must keep
   `pedestrian_margin` more; when no candidate is safe, the one with the most clearance is taken.

DART-style noise (`noisy_action`) perturbs the executed action while the clean action stays the
label, so demonstrations also cover the states a slightly wrong learner reaches.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from gtrl_common.errors import check
from gtrl_common.errors import GTRLError
from gtrl_jax.runtime import frame_stack

def _jax():
    """(jax, jax.numpy), imported on first use: `gtrl --help` builds ExpertConfig's flags without jax."""
    import jax  # start-up: gtrl --help imports this module
    import jax.numpy as jnp
    return jax, jnp


_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
_BIG = 1e9


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Planner grid, path tracking and safety-filter settings of the scripted expert."""

    resolution: float = 0.1
    """Planning grid cell size, metres."""
    wall_distance: float = 0.4
    """Extra clearance (beyond what a turn in place needs) over which the wall cost fades out, metres."""
    wall_weight: float = 6.0
    """Extra cost per cell (on top of 1) at the turn-in-place clearance, fading to 0 at +wall_distance."""
    blocked_cost: float = 200.0
    """Cost per cell where no heading of the footprint fits (finite: a start near a wall still has a way out)."""
    max_iterations: int = 0
    """Cap on Bellman-Ford sweeps (0 = 4 * (rows + cols) of the grid)."""
    lookahead: float = 0.8
    """Pure-pursuit carrot distance along the descent path, metres."""
    turn_gain: float = 2.5
    """omega = turn_gain * heading error (rad/s per rad), clipped to omega_max."""
    stop_angle: float = 1.0
    """Heading error (rad) above which the expert turns in place (v = 0)."""
    safety_margin: float = 0.08
    """Footprint clearance (m) the next step must keep, else the safety filter picks another action."""
    pedestrian_margin: float = 0.17
    """Extra clearance (m) kept to a pedestrian's predicted position (they may turn or speed up)."""

    def __post_init__(self):
        for name in ("resolution", "lookahead", "turn_gain", "stop_angle"):
            v = getattr(self, name)
            check(isinstance(v, (int, float)) and math.isfinite(v) and v > 0,
                  f"ExpertConfig.{name} must be a positive number, got {v!r}")
        for name in ("wall_distance", "wall_weight", "blocked_cost", "safety_margin",
                     "pedestrian_margin"):
            v = getattr(self, name)
            check(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0,
                  f"ExpertConfig.{name} must be a number >= 0, got {v!r}")
        check(isinstance(self.max_iterations, int) and self.max_iterations >= 0,
              f"ExpertConfig.max_iterations must be an integer >= 0, got {self.max_iterations!r}")


def cell_costs(world, env_cfg, cfg: ExpertConfig):
    """Host-side (ny, nx) float32 traversal cost per cell and the grid it lives on."""
    from envs.collision import footprint_circumradius  # start-up: gtrl --help imports this module
    from envs.occupancy import occupancy_grid

    grid = occupancy_grid(world, cfg.resolution)
    c = grid.clearance
    turn = footprint_circumradius(env_cfg.footprint_length, env_cfg.footprint_width) + env_cfg.collision_margin
    half = 0.5 * env_cfg.footprint_width + env_cfg.collision_margin
    fade = np.clip((turn + cfg.wall_distance - c) / max(cfg.wall_distance + (turn - half), 1e-6), 0.0, 1.0)
    cost = 1.0 + cfg.wall_weight * fade
    cost = np.where(c < half, cfg.blocked_cost, cost)
    return cost.astype(np.float32), grid


class Expert:
    """Scripted expert for one NavEnv. `field(goal)` per episode, then `action(field, pose, goal)`."""

    def __init__(self, env, cfg: ExpertConfig | None = None):
        jax, jnp = _jax()
        cfg = cfg or ExpertConfig()
        if not isinstance(cfg, ExpertConfig):
            raise GTRLError(f"cfg must be an ExpertConfig, got {type(cfg).__name__}")
        self.env, self.cfg = env.unwrapped, cfg
        cost, grid = cell_costs(self.env.world, self.env.config, cfg)
        self.cost = jnp.asarray(cost)
        self.origin = jnp.asarray(grid.origin, jnp.float32)
        self.shape = cost.shape
        ny, nx = cost.shape
        self.max_iterations = cfg.max_iterations or 4 * (ny + nx)
        self._candidates = self._candidate_lattice()

    # ------------------------------------------------------------------ planning
    def cell_of(self, xy):
        """(row, col) int32 of the cell containing xy (clipped to the grid)."""
        jax, jnp = _jax()
        ny, nx = self.shape
        res = self.cfg.resolution
        col = jnp.clip(jnp.floor((xy[..., 0] - self.origin[0]) / res).astype(jnp.int32), 0, nx - 1)
        row = jnp.clip(jnp.floor((xy[..., 1] - self.origin[1]) / res).astype(jnp.int32), 0, ny - 1)
        return row, col

    def cell_center(self, row, col):
        jax, jnp = _jax()
        res = self.cfg.resolution
        return jnp.stack([self.origin[0] + (col + 0.5) * res, self.origin[1] + (row + 0.5) * res], -1)

    def field(self, goal_xy):
        """(ny, nx) cost-to-go (metres x cost) from every cell to the goal's cell."""
        jax, jnp = _jax()
        ny, nx = self.shape
        res, cost = self.cfg.resolution, self.cost
        row, col = self.cell_of(jnp.asarray(goal_xy, jnp.float32))
        v0 = jnp.full((ny, nx), _BIG, jnp.float32).at[row, col].set(0.0)
        cpad = jnp.pad(cost, 1, constant_values=_BIG)
        # edge weight = step length x mean cost of the two cells (symmetric)
        weights = [res * math.hypot(dj, di) * 0.5 * (cost + cpad[1 + dj:1 + dj + ny, 1 + di:1 + di + nx])
                   for dj, di in _NEIGHBOURS]

        def sweep(v):
            vp = jnp.pad(v, 1, constant_values=_BIG)
            best = v
            for (dj, di), w in zip(_NEIGHBOURS, weights):
                best = jnp.minimum(best, vp[1 + dj:1 + dj + ny, 1 + di:1 + di + nx] + w)
            return best

        def cond(carry):
            _, changed, it = carry
            return changed & (it < self.max_iterations)

        def body(carry):
            v, _, it = carry
            nv = sweep(v)
            return nv, jnp.any(nv < v), it + 1

        v, _, _ = jax.lax.while_loop(cond, body, (v0, jnp.bool_(True), jnp.int32(0)))
        return v

    def carrot(self, field, pose, goal_xy):
        """Point `lookahead` metres down the field's steepest descent from the robot (or the goal)."""
        jax, jnp = _jax()
        ny, nx = self.shape
        fpad = jnp.pad(field, 1, constant_values=_BIG)
        steps = max(1, int(round(self.cfg.lookahead / self.cfg.resolution)))
        offsets = jnp.asarray(_NEIGHBOURS, jnp.int32)

        def descend(_, rc):
            r, c = rc
            vals = fpad[1 + r + offsets[:, 0], 1 + c + offsets[:, 1]]
            k = jnp.argmin(vals)
            better = vals[k] < field[r, c]
            return (jnp.where(better, jnp.clip(r + offsets[k, 0], 0, ny - 1), r),
                    jnp.where(better, jnp.clip(c + offsets[k, 1], 0, nx - 1), c))

        r, c = jax.lax.fori_loop(0, steps, descend, self.cell_of(pose[:2]))
        point = self.cell_center(r, c)
        near = jnp.linalg.norm(goal_xy - pose[:2]) < self.cfg.lookahead
        return jnp.where(near, goal_xy, point)

    # ------------------------------------------------------------------ control
    def nominal(self, field, pose, goal_xy):
        """Pure-pursuit (v, omega) towards the carrot."""
        jax, jnp = _jax()
        from envs.reward import wrap_angle  # start-up: gtrl --help imports this module

        env_cfg = self.env.config
        target = self.carrot(field, pose, goal_xy)
        d = target - pose[:2]
        alpha = wrap_angle(jnp.arctan2(d[1], d[0]) - pose[2])
        omega = jnp.clip(self.cfg.turn_gain * alpha, -env_cfg.omega_max, env_cfg.omega_max)
        v = env_cfg.v_max * jnp.maximum(jnp.cos(alpha), 0.0) ** 2
        v = jnp.where(jnp.abs(alpha) > self.cfg.stop_angle, 0.0, v)
        return v, omega

    def _candidate_lattice(self):
        jax, jnp = _jax()
        c = self.env.config
        vs = np.linspace(0.0, c.v_max, 5)
        ws = np.linspace(-c.omega_max, c.omega_max, 9)
        vv, ww = np.meshgrid(vs, ws)
        return jnp.asarray(np.stack([vv.ravel(), ww.ravel()], -1), jnp.float32)

    def predict(self, pose, v, omega, peds=None):
        """(end pose, min footprint clearance over the substeps) of one env step, as NavEnv
        moves; with `peds` (already advanced one step) their clearance less pedestrian_margin."""
        jax, jnp = _jax()
        c = self.env.config
        h = c.dt / c.physics_substeps

        def clearance(p):
            if peds is None:
                return self.env.clearance(p)
            # start-up: gtrl --help imports this module
            from envs.pedestrians import footprint_clearance
            to_peds = footprint_clearance(peds["xy"], p, c.footprint_length, c.footprint_width,
                                          c.pedestrian_radius)
            return jnp.minimum(self.env.clearance(p), to_peds - self.cfg.pedestrian_margin)

        def sub(p, _):
            x, y, yaw = p[0], p[1], p[2]
            np_ = jnp.stack([x + h * v * jnp.cos(yaw), y + h * v * jnp.sin(yaw), yaw + h * omega])
            return np_, clearance(np_)

        end, clear = jax.lax.scan(sub, pose, None, length=c.physics_substeps)
        return end, jnp.min(clear)

    def field_value(self, field, xy):
        r, c = self.cell_of(xy)
        return field[r, c]

    def command(self, field, pose, goal_xy, peds=None):
        """Safe (v, omega): the nominal pure-pursuit command unless it comes too close to an
        obstacle (or, with `peds` = state.info["peds"], to where a pedestrian walks next)."""
        jax, jnp = _jax()
        pose = jnp.asarray(pose, jnp.float32)
        goal_xy = jnp.asarray(goal_xy, jnp.float32)
        v, omega = self.nominal(field, pose, goal_xy)
        margin = self.env.config.collision_margin + self.cfg.safety_margin
        ahead = None if peds is None else self.pedestrians_ahead(peds)
        _, clear = self.predict(pose, v, omega, ahead)
        cand = self._candidates
        ends, clears = jax.vmap(lambda vw: self.predict(pose, vw[0], vw[1], ahead))(cand)
        score = jax.vmap(lambda e: self.field_value(field, e[:2]))(ends)
        # prefer safe candidates; among them the lowest cost-to-go, ties to the nominal command
        score = score + 1e-3 * jnp.abs(cand[:, 1] - omega) + jnp.where(clears >= margin, 0.0, _BIG)
        best = jnp.argmin(score)
        any_safe = jnp.any(clears >= margin)
        if peds is not None:            # boxed in by pedestrians: the most clearance
            best = jnp.where(any_safe, best, jnp.argmax(clears))
            use_nominal = clear >= margin
        else:
            use_nominal = (clear >= margin) | ~any_safe
        return jnp.where(use_nominal, v, cand[best, 0]), jnp.where(use_nominal, omega, cand[best, 1])

    def pedestrians_ahead(self, peds):
        """The pedestrians one step on, each walking straight at its speed towards its waypoint."""
        from envs.pedestrians import walk_on  # start-up: gtrl --help imports this module
        return {**peds, "xy": walk_on(peds, self.env.config.dt)[0]}

    def action(self, field, pose, goal_xy, peds=None):
        """The expert's normalised action (2,) in [-1, 1]: the inverse of NavEnv.command."""
        jax, jnp = _jax()
        c = self.env.config
        v, omega = self.command(field, pose, goal_xy, peds)
        a = jnp.stack([2.0 * v / c.v_max - 1.0, omega / c.omega_max])
        return jnp.clip(a, -1.0, 1.0)


def noisy_action(key, clean, noise_std):
    """DART: the executed action = clean + N(0, noise_std^2), clipped; record `clean` as the label."""
    jax, jnp = _jax()
    return jnp.clip(clean + noise_std * jax.random.normal(key, clean.shape), -1.0, 1.0)


def rollout(env, expert: Expert, keys, max_steps: int, noise_std: float = 0.0, record: bool = False,
            slots: int | None = None):
    """One expert episode per key ((N, 2) keys, start/goal from env.reset(key)), no auto-reset.

    Returns per-episode 'outcome' (1 success, 2 collision, 3 time-out, 0 unfinished), 'steps',
    'path_length', 'return', and with record=True per-step (T, N, ...) 'frame' (newest frame,
    uint8), 'goal' (the goal state of that same observation), 'action' (clean expert label)
    and 'active' (the step belongs to the episode). `slots`: see envs.rollout.run_episodes
    (all at once by default: the goal field each episode starts with costs more than its steps)."""
    jax, _ = _jax()
    from envs.rollout import run_episodes  # start-up: gtrl --help imports this module

    env = env.unwrapped
    ch = env.config.channels

    def begin(key):                 # the episode's goal field and noise key ride in info
        state = env.reset(key)
        return state.replace(info={**state.info, "expert_field": expert.field(state.info["goal_xy"]),
                                   "noise_key": jax.random.fold_in(key, 0x5EED)})

    def policy(state, t):
        clean = jax.vmap(expert.action)(state.info["expert_field"], state.info["pose"],
                                        state.info["goal_xy"], state.info.get("peds"))
        if noise_std <= 0:
            return clean, clean
        k = jax.vmap(jax.random.fold_in)(state.info["noise_key"], t)
        return jax.vmap(lambda kk, a: noisy_action(kk, a, noise_std))(k, clean), clean

    def record_step(state, clean):
        return {"frame": _to_uint8(frame_stack.newest(state.obs["image"], ch)),
                "goal": state.obs["goal"], "action": clean}

    return run_episodes(env, keys, max_steps, policy, record_step if record else None, begin,
                        slots)


def _to_uint8(image):
    """Float images in [0, 1] -> uint8 (images already uint8 pass through)."""
    jax, jnp = _jax()
    if image.dtype == jnp.uint8:
        return image
    return jnp.clip(jnp.round(image * 255.0), 0, 255).astype(jnp.uint8)


__all__ = ["ExpertConfig", "Expert", "cell_costs", "noisy_action", "rollout"]
