"""The paper's classical baseline: a "MoveBase"-style laser stack with the global map off.

It sees what a real robot's navigation stack sees, never the world map:
1. Laser (`scan`): `laser_beams` beams over `laser_fov_deg` (default the paper robot's Hokuyo,
   360 beams over ±120°) in a horizontal plane at `laser_height`, cast with the analytic
   caster's ray/primitive maths (envs/raycast.py) against the world's boxes and cylinders:
   an obstacle lower than the laser plane is invisible, the floor is never hit. Returns
   outside [laser_min_range, laser_max_range] are dropped; ranges get Gaussian noise
   (`range_noise_std`) drawn from the call's key.
2. Local costmap (`local_map` / `costmap`): a rolling `costmap_size` x `costmap_size` grid
   centred on the robot, axis-aligned with the robot frame, at `costmap_resolution`. Cells
   holding a beam end point of the current scan or of the last `memory_scans` scans (kept in
   the odometry frame and moved into the current robot frame, as move_base's obstacle layer
   keeps marks) are LETHAL; each keeps the point nearest to its centre. A windowed two-pass
   Euclidean distance transform that carries those points along gives every cell the nearest
   marked point (its position, not its cell's centre); move_base's inflation layer maps the
   distance d to a cost: 254 lethal, 253 inscribed (d <= inscribed radius +
   `inflation_margin`), 252 exp(-cost_scaling (d - that radius)) out to `inflation_radius`,
   0 beyond. Looked-up clearances are never smaller than the truth, and larger by at most the
   spacing of the held points (well under a cell; on average ~1 cm at 10 cm cells).
3. DWA (`dwa`): (v, omega) samples over the dynamic window reachable within one control
   period from the current velocity (accelerations `acc_v`, `acc_omega`; limits
   v in [0, v_max], |omega| <= omega_max of the env), each simulated as a constant-velocity
   unicycle arc for `sim_time` s. A trajectory is rejected when the robot's footprint (its
   outline, looked up in the costmap) comes closer than `safety_margin` to a marked point,
   i.e. touches a lethal cell of the costmap inflated by that margin (and by a robot already
   closer, no closer than now, down to the hard floor below). The others score
     w_heading  (1 - |bearing error at the end pose| / pi)
   + w_clearance min(min footprint clearance, clearance_cap) / clearance_cap
   + w_velocity v / v_max
   + w_progress (D(now) - min over the arc of D) / (v_max sim_time)
   and the best one is executed for one control period. D is the distance to the goal:
   with goal_metric="euclidean" the straight line and the bearing error is that to the goal
   (classic DWA); with "costmap" (default) D is the cost-to-go over the local costmap
   (`goal_field`: Bellman-Ford on a coarse copy, cells near marks blocked, space outside the
   window unknown and free, as navfn's allow_unknown) and the bearing error is that to its
   steepest descent: dwa_local_planner's goal-distance map. The goal enters only as the
   robot-relative goal (distance, bearing), from odometry: no map of the world, no global path.
4. Recovery: when no trajectory is admissible the robot turns in place, towards the goal's
   side or the freer side (`recovery_side`), step by step until one is again; when D has not
   dropped by `progress_epsilon` in `patience` steps (move_base's planner patience) it turns
   so for `recovery_steps` control periods. A turn is made only if one control period of it
   keeps the hard floor (collision_margin + a quarter cell) on the costmap, else the other
   way round; if neither fits, it escapes along the window sample whose next control period
   keeps the hard floor and ends farthest from the obstacles, else it stands still.

Everything is a pure jnp function of one env (`action(state, planner_state, key)`), jit- and
vmap-able like envs/expert.py; the small `PlannerState` (last command, recovery timer, stall
counter, the scan memory) is carried by `rollout` through `envs.rollout.run_episodes`.
The output is the env's NORMALISED action a in [-1, 1]^2 (the inverse of NavEnv.command).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal, NamedTuple

import numpy as np

from gtrl_common.errors import GTRLError, check

LETHAL, INSCRIBED, MAX_NON_LETHAL = 254.0, 253.0, 252.0   # move_base's cost values
# 16-neighbour moves of the cost-to-go (8 neighbours + knight moves: within 3 % of Euclidean)
_FIELD_MOVES = tuple((dj, di) for dj in range(-2, 3) for di in range(-2, 3)
                     if max(abs(dj), abs(di)) == 1 or sorted((abs(dj), abs(di))) == [1, 2])


def _jax():
    """(jax, jax.numpy), imported on first use: `gtrl --help` builds PlannerConfig's flags without jax."""
    import jax  # start-up: gtrl --help imports this module
    import jax.numpy as jnp
    return jax, jnp


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Laser, local costmap, DWA and recovery settings of the MoveBase-style baseline.

    The sensor is the paper robot's (Hokuyo: 360 beams over ±120°, 0.1-8 m), the costmap the
    paper's 8 x 8 m local one. The DWA weights, margins, horizon and patience were chosen on
    the fixed evaluation sets (seeds 10-14 x 20 episodes of lab and office, disjoint from the
    seeds 0-9 reported; 100 episodes a point, so differences of a few % are noise); the
    brackets in the field docs give what the alternatives scored (success lab / office)."""

    laser_beams: int = 360
    """Beams per scan, spread evenly over laser_fov_deg (the paper's Hokuyo: 360)."""
    laser_fov_deg: float = 240.0
    """Laser field of view, degrees, centred on the heading (the paper's Hokuyo: 240; 360 = all round scored the same)."""
    laser_min_range: float = 0.1
    """Returns nearer than this are dropped, metres."""
    laser_max_range: float = 8.0
    """Returns farther than this (or none) are dropped, metres."""
    laser_height: float = 0.2
    """Height of the scan plane above the floor, metres: lower obstacles are invisible."""
    laser_forward: float = 0.0
    """Laser mount ahead of the robot centre, metres (must lie inside the footprint)."""
    range_noise_std: float = 0.01
    """Std of the Gaussian noise added to every range, metres (a Hokuyo's ~1 cm; 0 = exact)."""
    costmap_size: float = 8.0
    """Side of the square rolling costmap centred on the robot, metres (the paper: 8)."""
    costmap_resolution: float = 0.1
    """Costmap cell size, metres (0.05 costs ~10x more per step for clearances within ~1 cm of these)."""
    memory_scans: int = 10
    """Earlier scans (odometry frame) whose end points stay marked besides the current one: covers the 120° blind sector (0 = none)."""
    inflation_margin: float = 0.05
    """Added to the footprint's inscribed radius for the INSCRIBED (253) cost band, metres."""
    inflation_radius: float = 0.6
    """Distance from a mark where the inflation cost reaches 0, metres."""
    cost_scaling: float = 5.0
    """Exponential decay rate of the inflation cost beyond the inscribed band, 1/m."""
    acc_v: float = 2.5
    """Linear acceleration limit of the dynamic window, m/s^2 (0.5 m/s per 0.2 s step)."""
    acc_omega: float = 4.0
    """Angular acceleration limit of the dynamic window, rad/s^2 (0.8 rad/s per step)."""
    v_samples: int = 7
    """Linear-velocity samples across the dynamic window."""
    omega_samples: int = 21
    """Angular-velocity samples across the dynamic window (omega = 0 is always added)."""
    sim_time: float = 1.6
    """Forward-simulation horizon of each (v, omega) sample, seconds (2.0 / 2.5 s: fewer successes, the arcs get blocked)."""
    sim_step: float = 0.1
    """Time between the simulated poses that are checked and scored, seconds."""
    safety_margin: float = 0.12
    """Footprint clearance to the nearest mark below which a trajectory is rejected, metres (0.08: office 81 % vs 88 %)."""
    clearance_cap: float = 0.5
    """Clearance above which the clearance score stops growing, metres."""
    goal_metric: Literal["euclidean", "costmap"] = "costmap"
    """Goal distance D of the scores: straight line (classic DWA: lab 90 %, office 38 %: stuck behind walls) or the cost-to-go over the local costmap (99 % / 96 %)."""
    field_resolution: float = 0.2
    """Cell size of the coarse grid the costmap cost-to-go is computed on, metres."""
    field_iterations: int = 0
    """Bellman-Ford sweeps of the cost-to-go (0 = twice the coarse grid's side in cells)."""
    field_wall_weight: float = 2.0
    """Extra cost-to-go per metre, on top of 1, at the inflation cost's maximum (scaled by cost / 252; 6: no better, office 86 %)."""
    w_heading: float = 0.3
    """Weight of the end-pose heading score (1.0: lab 97 % vs 99 %; a strong pull to face the goal corner-cuts)."""
    w_clearance: float = 1.0
    """Weight of the capped minimum footprint clearance score (0.3: lab 60 % vs 77 % with the straight-line metric, office 65 % vs 74 %)."""
    w_velocity: float = 0.2
    """Weight of the forward-speed score."""
    w_progress: float = 1.0
    """Weight of the goal-distance reduction along the trajectory (2.0: office 84 %)."""
    min_v: float = 0.05
    """Samples slower than this and turning slower than min_omega count as standing still and are never taken, m/s."""
    min_omega: float = 0.2
    """Turn rate below which a sample with v < min_v counts as standing still, rad/s."""
    recovery_steps: int = 8
    """Control periods of one patience recovery turn (8 x 0.2 s at omega_max: ~145°)."""
    recovery_omega: float = 1.0
    """Recovery turn rate as a fraction of the env's omega_max."""
    recovery_side: Literal["goal", "free"] = "free"
    """Recovery turns towards the goal's side or the side with the longer mean laser range."""
    patience: int = 40
    """Steps without progress_epsilon of progress in D before a recovery turn (0 = never: office 95 %; 25: 88 %; 60: 94 %; 40: 96 %)."""
    progress_epsilon: float = 0.3
    """Reduction of the goal distance D that counts as progress for the patience counter, metres."""

    def __post_init__(self):
        def integer(name, low):
            v = getattr(self, name)
            check(isinstance(v, int) and not isinstance(v, bool) and v >= low,
                  f"PlannerConfig.{name} must be an integer >= {low}, got {v!r}")

        def number(name, low=0.0, strict=True):
            v = getattr(self, name)
            check(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
                  f"PlannerConfig.{name} must be a finite number, got {v!r}")
            check(v > low if strict else v >= low,
                  f"PlannerConfig.{name} must be {'>' if strict else '>='} {low}, got {v!r}")

        integer("laser_beams", 1)
        integer("memory_scans", 0)
        integer("v_samples", 1)
        integer("omega_samples", 1)
        integer("recovery_steps", 1)
        integer("patience", 0)
        integer("field_iterations", 0)
        for name in ("laser_fov_deg", "laser_max_range", "laser_height", "costmap_size",
                     "costmap_resolution", "inflation_radius", "acc_v", "acc_omega", "sim_time",
                     "sim_step", "clearance_cap", "recovery_omega", "progress_epsilon",
                     "field_resolution"):
            number(name)
        for name in ("laser_min_range", "range_noise_std", "inflation_margin", "cost_scaling", "field_wall_weight",
                     "safety_margin", "w_heading", "w_clearance", "w_velocity", "w_progress",
                     "min_v", "min_omega"):
            number(name, strict=False)
        number("laser_forward", low=-math.inf)
        check(self.laser_fov_deg <= 360.0, f"PlannerConfig.laser_fov_deg must be <= 360, got {self.laser_fov_deg}")
        check(self.laser_min_range < self.laser_max_range,
              f"PlannerConfig.laser_min_range ({self.laser_min_range}) must be < laser_max_range "
              f"({self.laser_max_range})")
        check(self.costmap_resolution * 4 <= self.costmap_size,
              f"PlannerConfig.costmap_resolution ({self.costmap_resolution} m) must be at most a "
              f"quarter of costmap_size ({self.costmap_size} m)")
        check(self.sim_step <= self.sim_time,
              f"PlannerConfig.sim_step ({self.sim_step}) must be <= sim_time ({self.sim_time})")
        check(self.recovery_omega <= 1.0,
              f"PlannerConfig.recovery_omega is a fraction of omega_max, must be <= 1, got {self.recovery_omega}")
        check(self.goal_metric in ("euclidean", "costmap"),
              f"PlannerConfig.goal_metric must be 'euclidean' or 'costmap', got {self.goal_metric!r}")
        check(self.field_resolution * 4 <= self.costmap_size,
              f"PlannerConfig.field_resolution ({self.field_resolution} m) must be at most a "
              f"quarter of costmap_size ({self.costmap_size} m)")
        check(self.recovery_side in ("goal", "free"),
              f"PlannerConfig.recovery_side must be 'goal' or 'free', got {self.recovery_side!r}")


class PlannerState(NamedTuple):
    """What the planner carries from one control step to the next (one env; vmap adds a batch axis)."""
    v: Any               # last commanded linear velocity, m/s (= odometry: the servos are deadbeat)
    omega: Any           # last commanded angular velocity, rad/s
    recovery: Any        # int32 control periods of a patience recovery turn left (0 = none)
    blocked: Any         # bool: the last step found no admissible trajectory (it turned)
    direction: Any       # +1 / -1: the recovery turn's sense
    best_dist: Any       # smallest goal distance (goal metric) since the last progress / recovery
    stall: Any           # int32 steps since the distance last dropped by progress_epsilon
    memory: Any          # (memory_scans, beams, 2) earlier end points, odometry (world) frame
    memory_valid: Any    # (memory_scans, beams) bool


class LocalMap(NamedTuple):
    """The rolling local costmap (robot frame, N x N cells; row = y, column = x)."""
    occupied: Any        # (N, N) bool: cells holding a beam end point (LETHAL)
    nearest: Any         # (N, N, 2) the nearest marked point to each cell centre
    distance: Any        # (N, N) distance from each cell centre to it, m (capped at the window)
    cost: Any            # (N, N) move_base inflation cost: 254 lethal, 253 inscribed, decaying, 0


class DWAPlanner:
    """Laser + rolling local costmap + DWA + in-place recovery for one NavEnv (module docstring)."""

    def __init__(self, env, cfg: PlannerConfig | None = None):
        jax, jnp = _jax()
        from envs.raycast import analytic_scene  # start-up: gtrl --help imports this module

        cfg = cfg or PlannerConfig()
        if not isinstance(cfg, PlannerConfig):
            raise GTRLError(f"cfg must be a PlannerConfig, got {type(cfg).__name__}")
        self.env, self.cfg = env.unwrapped, cfg
        ec = self.env.config
        check(abs(cfg.laser_forward) < 0.5 * ec.footprint_length,
              f"PlannerConfig.laser_forward ({cfg.laser_forward} m) must lie inside the footprint "
              f"(|x| < {0.5 * ec.footprint_length} m)")
        self.scene = analytic_scene(self.env.arrays, cfg.laser_height)
        fov = math.radians(cfg.laser_fov_deg)
        if cfg.laser_fov_deg >= 360.0:
            angles = -math.pi + fov * np.arange(cfg.laser_beams) / cfg.laser_beams
        else:
            angles = np.linspace(-0.5 * fov, 0.5 * fov, cfg.laser_beams) if cfg.laser_beams > 1 \
                else np.zeros(1)
        self.angles = angles.astype(np.float32)
        self._dirs = (np.cos(angles).astype(np.float32), np.sin(angles).astype(np.float32),
                      np.zeros(cfg.laser_beams, np.float32))
        self.cells = max(4, int(round(cfg.costmap_size / cfg.costmap_resolution)))
        self.half = 0.5 * self.cells * cfg.costmap_resolution
        self.inscribed = 0.5 * min(ec.footprint_length, ec.footprint_width)
        reach = max(cfg.inflation_radius, cfg.clearance_cap, cfg.safety_margin, self.inscribed + cfg.inflation_margin)
        self.window = int(math.ceil(reach / cfg.costmap_resolution)) + 1   # EDT window, cells
        # footprint outline points in the robot frame, at most one cell apart
        hx, hy = 0.5 * ec.footprint_length, 0.5 * ec.footprint_width
        step = cfg.costmap_resolution
        nx_, ny_ = max(2, int(math.ceil(2 * hx / step)) + 1), max(2, int(math.ceil(2 * hy / step)) + 1)
        xs, ys = np.linspace(-hx, hx, nx_), np.linspace(-hy, hy, ny_)
        outline = np.concatenate([np.stack([xs, np.full_like(xs, hy)], -1), np.stack([xs, np.full_like(xs, -hy)], -1),
                                  np.stack([np.full_like(ys, hx), ys], -1), np.stack([np.full_like(ys, -hx), ys], -1)])
        self.outline = outline.astype(np.float32)
        self.horizon = max(1, int(round(cfg.sim_time / cfg.sim_step)))
        # coarse grid of the cost-to-go (same window as the costmap)
        m = max(4, int(round(cfg.costmap_size / cfg.field_resolution)))
        self.field_cells, self.field_half = m, 0.5 * m * cfg.field_resolution
        c = (np.arange(m) + 0.5) * cfg.field_resolution - self.field_half
        self.field_centers = np.stack(np.meshgrid(c, c), -1).astype(np.float32)
        border = np.zeros((m, m), bool)
        border[0, :] = border[-1, :] = border[:, 0] = border[:, -1] = True
        self.field_border = border
        self.field_iterations = cfg.field_iterations or 2 * m
        robot = np.zeros((m, m), bool)
        robot[m // 2 - 1:m // 2 + 1, m // 2 - 1:m // 2 + 1] = True
        self.field_robot = robot
        # a band of blocked cells along a wall is >= 2 cells wide, so no knight move jumps it
        self.block_radius = 0.5 * ec.footprint_width + 0.25 * cfg.field_resolution
        self.hard_margin = ec.collision_margin + 0.25 * cfg.costmap_resolution

    # ------------------------------------------------------------------ state
    def init(self, state) -> PlannerState:
        """The planner state at an episode's start (at rest, no memory): `init(env_state)`."""
        return self.init_at(state.info["pose"], state.info["goal_xy"])

    def init_at(self, pose, goal_xy) -> PlannerState:
        jax, jnp = _jax()
        pose, goal_xy = jnp.asarray(pose, jnp.float32), jnp.asarray(goal_xy, jnp.float32)
        k, b = self.cfg.memory_scans, self.cfg.laser_beams
        zero = jnp.float32(0.0)
        return PlannerState(v=zero, omega=zero, recovery=jnp.int32(0), blocked=jnp.bool_(False),
                            direction=jnp.float32(1.0),
                            best_dist=jnp.float32(1e6), stall=jnp.int32(0),
                            memory=jnp.zeros((k, b, 2), jnp.float32),
                            memory_valid=jnp.zeros((k, b), bool))

    # ------------------------------------------------------------------ laser
    def scan(self, pose, key=None):
        """(ranges (B,) float32, valid (B,) bool) of one noisy scan from pose (x, y, yaw); invalid
        beams (no return within [min, max] range) hold laser_max_range."""
        jax, jnp = _jax()
        from envs.raycast import cast_analytic  # start-up: gtrl --help imports this module

        cfg = self.cfg
        pose = jnp.asarray(pose, jnp.float32)
        c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
        ox, oy = pose[0] + cfg.laser_forward * c, pose[1] + cfg.laser_forward * s
        t, _ = cast_analytic(self.scene, ox, oy, c, s, self._dirs)
        if key is not None and cfg.range_noise_std > 0:
            t = t + cfg.range_noise_std * jax.random.normal(key, t.shape)
        valid = jnp.isfinite(t) & (t >= cfg.laser_min_range) & (t <= cfg.laser_max_range)
        return jnp.where(valid, t, jnp.float32(cfg.laser_max_range)), valid

    def endpoints(self, ranges):
        """(B, 2) robot-frame end points of a scan's beams."""
        jax, jnp = _jax()
        return jnp.stack([self.cfg.laser_forward + ranges * self._dirs[0], ranges * self._dirs[1]], -1)

    # ------------------------------------------------------------------ costmap
    def cell_of(self, xy):
        """(row, col) int32 of the costmap cells holding robot-frame points xy (..., 2); may lie outside."""
        jax, jnp = _jax()
        res = self.cfg.costmap_resolution
        col = jnp.floor((xy[..., 0] + self.half) / res).astype(jnp.int32)
        row = jnp.floor((xy[..., 1] + self.half) / res).astype(jnp.int32)
        return row, col

    def cell_centers(self):
        """(N, N, 2) robot-frame centres of the costmap cells (row = y, column = x)."""
        jax, jnp = _jax()
        c = (jnp.arange(self.cells, dtype=jnp.float32) + 0.5) * self.cfg.costmap_resolution - self.half
        return jnp.stack(jnp.meshgrid(c, c), -1)

    def marks(self, points, valid):
        """((N, N) bool marked cells, (N, N, 2) the robot-frame point held by each marked cell)
        for the valid robot-frame points (P, 2); points outside the map are dropped."""
        jax, jnp = _jax()
        n = self.cells
        row, col = self.cell_of(points)
        inside = valid & (row >= 0) & (row < n) & (col >= 0) & (col < n)
        res = self.cfg.costmap_resolution
        cid = jnp.where(inside, row * n + col, n * n)                      # n * n: dropped
        centre = jnp.stack([(col + 0.5) * res - self.half, (row + 0.5) * res - self.half], -1)
        dc = jnp.linalg.norm(points - centre, axis=-1)
        # each cell holds the point nearest to its centre: along a wall the held points then
        # lie about a cell apart, evenly
        mind = jnp.full(n * n + 1, jnp.inf).at[cid].min(dc)
        keep = jnp.where(dc <= mind[cid], cid, n * n)
        occ = jnp.zeros(n * n, bool).at[cid].set(True, mode="drop").reshape(n, n)
        held = jnp.zeros((n * n, 2), jnp.float32).at[keep].set(points.astype(jnp.float32), mode="drop")
        return occ, held.reshape(n, n, 2)

    def nearest(self, occupied, held):
        """(distance (N, N) m, nearest mark (N, N, 2)): for each cell centre the nearest marked
        point (its exact position, not its cell's centre) within `window` cells, by a windowed
        two-pass Euclidean distance transform that carries the points along (row pass: nearest
        |dx| in the row; column pass: min dx^2 + dy^2 over the rows). Beyond the window the
        distance is capped at window cells and the point lies far away."""
        jax, jnp = _jax()
        n, w = self.cells, self.window
        cen = (jnp.arange(n, dtype=jnp.float32) + 0.5) * self.cfg.costmap_resolution - self.half
        far = jnp.float32(1e4)
        # row pass: among the marks of the same row within +-w cells, the nearest in |dx|
        # (the candidates are stacked and reduced with argmin: a chain of selects would be
        # recomputed by XLA inside each of its outputs)
        occ_p = jnp.pad(occupied, ((0, 0), (w, w)))
        held_p = jnp.pad(held, ((0, 0), (w, w), (0, 0)), constant_values=far)
        hx = jnp.stack([held_p[:, w + k:w + k + n, 0] for k in range(-w, w + 1)])     # (K, N, N)
        hy = jnp.stack([held_p[:, w + k:w + k + n, 1] for k in range(-w, w + 1)])
        mk = jnp.stack([occ_p[:, w + k:w + k + n] for k in range(-w, w + 1)])
        dx = jnp.where(mk, jnp.abs(hx - cen[None, None, :]), far)
        best = jnp.argmin(dx, axis=0)[None]
        hit = jnp.take_along_axis(mk, best, 0)[0]
        px = jnp.where(hit, jnp.take_along_axis(hx, best, 0)[0], far)
        py = jnp.where(hit, jnp.take_along_axis(hy, best, 0)[0], far)
        # column pass: over the rows within +-w cells, the smallest dx^2 + dy^2
        px_p = jnp.pad(px, ((w, w), (0, 0)), constant_values=far)
        py_p = jnp.pad(py, ((w, w), (0, 0)), constant_values=far)
        cx = jnp.stack([px_p[w + k:w + k + n, :] for k in range(-w, w + 1)])
        cy = jnp.stack([py_p[w + k:w + k + n, :] for k in range(-w, w + 1)])
        e2 = (cx - cen[None, None, :]) ** 2 + (cy - cen[None, :, None]) ** 2
        best = jnp.argmin(e2, axis=0)[None]
        d2 = jnp.take_along_axis(e2, best, 0)[0]
        qx = jnp.take_along_axis(cx, best, 0)[0]
        qy = jnp.take_along_axis(cy, best, 0)[0]
        cap = jnp.float32(w * self.cfg.costmap_resolution)
        dist = jnp.minimum(jnp.sqrt(d2), cap)
        return dist, jnp.stack([qx, qy], -1)

    def inflation_cost(self, dist):
        """move_base's inflation-layer cost of cells at distance `dist` (m) from a mark."""
        jax, jnp = _jax()
        cfg = self.cfg
        r_in = self.inscribed + cfg.inflation_margin
        decay = MAX_NON_LETHAL * jnp.exp(-cfg.cost_scaling * (dist - r_in))
        cost = jnp.where(dist <= cfg.inflation_radius, decay, 0.0)
        return jnp.where(dist <= r_in, INSCRIBED, cost).astype(jnp.float32)

    def local_map(self, points, valid) -> LocalMap:
        """The rolling local costmap of robot-frame end points (P, 2) with a validity mask."""
        _, jnp = _jax()
        occ, held = self.marks(points, valid)
        dist, near = self.nearest(occ, held)
        cost = jnp.where(occ, LETHAL, self.inflation_cost(dist)).astype(jnp.float32)
        return LocalMap(occupied=occ, nearest=near, distance=dist, cost=cost)

    def costmap(self, points, valid) -> dict:
        """{'occupied', 'distance', 'cost', 'nearest'} (N, N) of robot-frame end points (P, 2)."""
        return self.local_map(points, valid)._asdict()

    def lookup(self, lmap: LocalMap, xy):
        """Distance (m) from robot-frame points xy (..., 2) to the nearest mark of their cell's
        nearest-mark table (exact to the point, not the cell); outside the map: the cap."""
        jax, jnp = _jax()
        n, res = self.cells, self.cfg.costmap_resolution
        # the 2 x 2 cells whose centres surround xy: the nearest of their nearest marks
        c0 = jnp.floor((xy[..., 0] + self.half) / res - 0.5).astype(jnp.int32)
        r0 = jnp.floor((xy[..., 1] + self.half) / res - 0.5).astype(jnp.int32)
        cap = jnp.float32(self.window * res)
        d = jnp.full(xy.shape[:-1], cap)
        for dr in (0, 1):
            for dc in (0, 1):
                p = lmap.nearest[jnp.clip(r0 + dr, 0, n - 1), jnp.clip(c0 + dc, 0, n - 1)]
                d = jnp.minimum(d, jnp.linalg.norm(xy - p, axis=-1))
        row, col = self.cell_of(xy)
        inside = (row >= 0) & (row < n) & (col >= 0) & (col < n)
        return jnp.where(inside, d, cap)

    def footprint_clearance(self, lmap: LocalMap, poses):
        """Footprint clearance (m) on the local costmap at robot-frame poses (..., 3)."""
        jax, jnp = _jax()
        c, s = jnp.cos(poses[..., 2])[..., None], jnp.sin(poses[..., 2])[..., None]
        ox, oy = self.outline[:, 0], self.outline[:, 1]
        pts = jnp.stack([poses[..., 0:1] + c * ox - s * oy, poses[..., 1:2] + s * ox + c * oy], -1)
        return self.lookup(lmap, pts).min(axis=-1)

    # ------------------------------------------------------------------ cost-to-go
    def goal_field(self, lmap: LocalMap, goal_rel):
        """(M, M) cost-to-go (m) to the robot-frame goal over the coarse grid of the local costmap.

        Cells whose centre is nearer than half the footprint width (+ a quarter cell) to a mark
        are blocked; the others cost 1 + field_wall_weight * inflation cost / 252 per metre
        (16-neighbour moves). Space outside the window is unknown, hence free (as navfn's
        allow_unknown): the border cells are seeded with their straight-line distance to the
        goal, and so are the cells within 2.5 cells of the goal if it lies inside;
        `field_iterations` synchronous Bellman-Ford sweeps."""
        jax, jnp = _jax()
        cfg, m, r = self.cfg, self.field_cells, self.cfg.field_resolution
        big = jnp.float32(1e6)
        centers = jnp.asarray(self.field_centers)
        d_c = self.lookup(lmap, centers)
        blocked = d_c < self.block_radius
        cost = 1.0 + cfg.field_wall_weight * self.inflation_cost(d_c) / MAX_NON_LETHAL
        cost = jnp.minimum(cost, 1.0 + cfg.field_wall_weight)
        to_goal = jnp.linalg.norm(centers - goal_rel, axis=-1)
        near_goal = to_goal <= 2.5 * r          # exact straight-line values around the goal
        seed = jnp.where(jnp.asarray(self.field_border) | near_goal, to_goal, big)
        blocked = blocked & ~jnp.asarray(self.field_robot)   # the robot's own 2 x 2 cells stay open
        seed = jnp.where(blocked, big, seed)
        cpad = jnp.pad(cost, 2, constant_values=1e3)
        weights = [r * math.hypot(dj, di) * 0.5 * (cost + cpad[2 + dj:2 + dj + m, 2 + di:2 + di + m])
                   for dj, di in _FIELD_MOVES]

        def sweep(_, f):
            fp = jnp.pad(f, 2, constant_values=big)
            best = f
            for (dj, di), w in zip(_FIELD_MOVES, weights):
                best = jnp.minimum(best, fp[2 + dj:2 + dj + m, 2 + di:2 + di + m] + w)
            return jnp.where(blocked, big, best)

        f = jax.lax.fori_loop(0, self.field_iterations, sweep, seed)
        finite = f < 0.5 * big
        cap = jnp.max(jnp.where(finite, f, 0.0)) + 1.0
        return jnp.where(finite, f, cap)

    def field_at(self, field, xy):
        """Bilinear cost-to-go at robot-frame points xy (..., 2) (clamped to the grid)."""
        jax, jnp = _jax()
        m, r = self.field_cells, self.cfg.field_resolution
        u = jnp.clip((xy[..., 0] + self.field_half) / r - 0.5, 0.0, m - 1.0)
        w = jnp.clip((xy[..., 1] + self.field_half) / r - 0.5, 0.0, m - 1.0)
        i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, m - 2)
        j0 = jnp.clip(jnp.floor(w).astype(jnp.int32), 0, m - 2)
        fu, fw = u - i0, w - j0
        f00, f01 = field[j0, i0], field[j0, i0 + 1]
        f10, f11 = field[j0 + 1, i0], field[j0 + 1, i0 + 1]
        return (1 - fw) * ((1 - fu) * f00 + fu * f01) + fw * ((1 - fu) * f10 + fu * f11)

    # ------------------------------------------------------------------ DWA
    def samples(self, v0, omega0):
        """(S, 2) (v, omega) samples of the dynamic window around the current velocity."""
        jax, jnp = _jax()
        cfg, ec = self.cfg, self.env.config
        dt = ec.dt
        v_lo, v_hi = jnp.maximum(0.0, v0 - cfg.acc_v * dt), jnp.minimum(ec.v_max, v0 + cfg.acc_v * dt)
        w_lo = jnp.maximum(-ec.omega_max, omega0 - cfg.acc_omega * dt)
        w_hi = jnp.minimum(ec.omega_max, omega0 + cfg.acc_omega * dt)
        fv = jnp.linspace(0.0, 1.0, cfg.v_samples) if cfg.v_samples > 1 else jnp.ones(1)
        fw = jnp.linspace(0.0, 1.0, cfg.omega_samples) if cfg.omega_samples > 1 else jnp.full(1, 0.5)
        vs = v_lo + fv * (v_hi - v_lo)
        ws = jnp.concatenate([w_lo + fw * (w_hi - w_lo), jnp.clip(jnp.zeros(1), w_lo, w_hi)])
        vv, ww = jnp.meshgrid(vs, ws)
        return jnp.stack([vv.ravel(), ww.ravel()], -1)

    def trajectories(self, vw):
        """(S, T, 3) robot-frame poses at sim_step, 2 sim_step, ... of constant-(v, omega) arcs."""
        jax, jnp = _jax()
        t = (jnp.arange(1, self.horizon + 1, dtype=jnp.float32) * self.cfg.sim_step)[None, :]
        v, w = vw[:, 0:1], vw[:, 1:2]
        a = w * t
        x = v * t * jnp.sinc(a / jnp.pi)
        y = v * t * jnp.sin(0.5 * a) * jnp.sinc(a / (2 * jnp.pi))
        return jnp.stack([x, y, a], -1)

    def dwa(self, lmap: LocalMap, goal_rel, v0, omega0):
        """Best sample of the dynamic window: ((v, omega), any admissible, info dict)."""
        jax, jnp = _jax()
        from envs.reward import wrap_angle  # start-up: gtrl --help imports this module

        cfg, ec = self.cfg, self.env.config
        vw = self.samples(v0, omega0)
        traj = self.trajectories(vw)
        clear_t = self.footprint_clearance(lmap, traj)                             # (S, T)
        clear = clear_t.min(axis=-1)
        k = min(self.horizon, max(1, int(round(ec.dt / cfg.sim_step))))          # one control period
        clear_step = clear_t[:, :k].min(axis=-1)
        now = self.footprint_clearance(lmap, jnp.zeros(3))
        # a robot already inside the margin may still move away (never below the hard floor)
        margin = jnp.clip(now - 0.02, self.hard_margin, cfg.safety_margin)
        dgoal = jnp.linalg.norm(goal_rel - traj[..., :2], axis=-1)                  # (S, T)
        # plans aim well inside the goal circle: an arc that only grazes it is re-planned
        # every step and can slide past
        at_goal = dgoal <= 0.5 * ec.goal_radius
        reached = jnp.any(at_goal, axis=-1)
        end = traj[:, -1]
        if cfg.goal_metric == "costmap":
            field = self.goal_field(lmap, goal_rel)
            d0 = self.field_at(field, jnp.zeros(2))
            dist_to_goal = jnp.where(at_goal, 0.0, self.field_at(field, traj[..., :2]))
            h = 0.5 * cfg.field_resolution      # heading: along the steepest descent at the end pose
            gx = self.field_at(field, end[:, :2] + jnp.array([h, 0.0])) - self.field_at(field, end[:, :2] - jnp.array([h, 0.0]))
            gy = self.field_at(field, end[:, :2] + jnp.array([0.0, h])) - self.field_at(field, end[:, :2] - jnp.array([0.0, h]))
            bearing = wrap_angle(jnp.arctan2(-gy, -gx) - end[:, 2])
        else:
            field = None
            d0 = jnp.linalg.norm(goal_rel)
            dist_to_goal = jnp.where(at_goal, 0.0, dgoal)
            rel = goal_rel - end[:, :2]
            bearing = wrap_angle(jnp.arctan2(rel[:, 1], rel[:, 0]) - end[:, 2])
        heading = jnp.where(reached, 1.0, 1.0 - jnp.abs(bearing) / jnp.pi)
        progress = (d0 - dist_to_goal.min(axis=-1)) / (ec.v_max * cfg.sim_time)
        clearance = jnp.minimum(clear, cfg.clearance_cap) / cfg.clearance_cap
        score = (cfg.w_heading * heading + cfg.w_clearance * clearance
                 + cfg.w_velocity * vw[:, 0] / ec.v_max + cfg.w_progress * progress)
        moving = (vw[:, 0] >= cfg.min_v) | (jnp.abs(vw[:, 1]) >= cfg.min_omega)
        safe = (clear >= margin) & moving
        # escape moves: the next control period keeps the hard floor; the one that ends
        # farthest from the obstacles wins
        hard = (clear_step >= self.hard_margin) & moving
        best = jnp.argmax(jnp.where(safe, score, -jnp.inf))
        best_hard = jnp.argmax(jnp.where(hard, clear_t[:, k - 1] + 1e-3 * score, -jnp.inf))
        info = {"samples": vw, "clearance": clear, "score": score, "admissible": safe,
                "clearance_now": now, "any_hard": jnp.any(hard), "hard_command": vw[best_hard],
                "field": field, "goal_distance": d0}
        return vw[best], jnp.any(safe), info

    def turn_is_clear(self, lmap: LocalMap, omega):
        """Whether turning in place at omega for one control period keeps the hard margin."""
        jax, jnp = _jax()
        ec = self.env.config
        t = jnp.linspace(0.0, ec.dt, 5)[1:]
        poses = jnp.stack([jnp.zeros_like(t), jnp.zeros_like(t), omega * t], -1)
        return jnp.min(self.footprint_clearance(lmap, poses)) >= self.hard_margin

    # ------------------------------------------------------------------ control
    def command(self, pose, goal_xy, pstate: PlannerState, key):
        """((v, omega), new PlannerState, info) for one env at odometry pose (x, y, yaw) and goal."""
        jax, jnp = _jax()
        cfg, ec = self.cfg, self.env.config
        pose = jnp.asarray(pose, jnp.float32)
        goal_xy = jnp.asarray(goal_xy, jnp.float32)
        c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
        to_robot = lambda p: jnp.stack([c * (p[..., 0] - pose[0]) + s * (p[..., 1] - pose[1]),
                                        -s * (p[..., 0] - pose[0]) + c * (p[..., 1] - pose[1])], -1)
        to_world = lambda p: jnp.stack([pose[0] + c * p[..., 0] - s * p[..., 1],
                                        pose[1] + s * p[..., 0] + c * p[..., 1]], -1)
        # the robot-relative goal (distance, bearing), as odometry gives it
        goal_rel = to_robot(goal_xy)
        bearing = jnp.arctan2(goal_rel[1], goal_rel[0])

        ranges, valid = self.scan(pose, key)
        pts = self.endpoints(ranges)
        all_pts = jnp.concatenate([pts, to_robot(pstate.memory).reshape(-1, 2)])
        all_valid = jnp.concatenate([valid, pstate.memory_valid.reshape(-1)])
        lmap = self.local_map(all_pts, all_valid)

        (v_dwa, w_dwa), any_ok, info = self.dwa(lmap, goal_rel, pstate.v, pstate.omega)

        # planner patience: no progress for `patience` steps -> a recovery turn of recovery_steps
        d_metric = info["goal_distance"]        # in the goal metric (the cost-to-go or straight)
        progressed = d_metric < pstate.best_dist - cfg.progress_epsilon
        stall = jnp.where(progressed, 0, pstate.stall + 1)
        best_dist = jnp.where(progressed, d_metric, pstate.best_dist)
        stalled = (stall >= cfg.patience) if cfg.patience > 0 else jnp.bool_(False)
        in_turn = pstate.recovery > 0
        # nothing admissible -> turn in place, re-checked every step, until something is
        blocked = ~any_ok
        if cfg.recovery_side == "goal":
            side = jnp.where(bearing >= 0, 1.0, -1.0)
        else:
            left = jnp.where(self.angles > 0, ranges, 0.0).sum() / max(int((self.angles > 0).sum()), 1)
            right = jnp.where(self.angles < 0, ranges, 0.0).sum() / max(int((self.angles < 0).sum()), 1)
            side = jnp.where(left >= right, 1.0, -1.0)
        fresh = ~in_turn & ~pstate.blocked          # a new recovery picks its side
        start_turn = ~in_turn & stalled
        recovering = in_turn | start_turn | blocked
        direction = jnp.where(fresh & recovering, side, pstate.direction).astype(jnp.float32)
        recovery = jnp.where(start_turn, cfg.recovery_steps, pstate.recovery)
        stall = jnp.where(start_turn | blocked, 0, stall)
        best_dist = jnp.where(start_turn | blocked, d_metric, best_dist)
        w_rec = cfg.recovery_omega * ec.omega_max
        fwd_ok = self.turn_is_clear(lmap, direction * w_rec)
        back_ok = self.turn_is_clear(lmap, -direction * w_rec)
        # the turn if it keeps the hard floor (else the other way), else the escape move,
        # else stand still
        v_rec = jnp.where(fwd_ok | back_ok | ~info["any_hard"], 0.0, info["hard_command"][0])
        w_turn = jnp.where(fwd_ok, direction * w_rec, jnp.where(back_ok, -direction * w_rec,
                                                                 jnp.where(info["any_hard"], info["hard_command"][1], 0.0)))
        direction = jnp.where(recovering & ~fwd_ok & back_ok, -direction, direction)
        v = jnp.where(recovering, v_rec, v_dwa)
        omega = jnp.where(recovering, w_turn, w_dwa)
        v = jnp.clip(v, 0.0, ec.v_max)
        omega = jnp.clip(omega, -ec.omega_max, ec.omega_max)

        k = cfg.memory_scans
        if k:
            memory = jnp.concatenate([to_world(pts)[None], pstate.memory[:-1]])
            memory_valid = jnp.concatenate([valid[None], pstate.memory_valid[:-1]])
        else:
            memory, memory_valid = pstate.memory, pstate.memory_valid
        new = PlannerState(v=v.astype(jnp.float32), omega=omega.astype(jnp.float32),
                           recovery=jnp.maximum(recovery - 1, 0).astype(jnp.int32),
                           blocked=blocked, direction=direction, best_dist=best_dist.astype(jnp.float32),
                           stall=stall.astype(jnp.int32), memory=memory, memory_valid=memory_valid)
        info = {**info, "recovering": recovering, "any_admissible": any_ok, "ranges": ranges,
                "valid": valid, "local_map": lmap}
        return (v, omega), new, info

    def action_at(self, pose, goal_xy, pstate: PlannerState, key):
        """(normalised action (2,) in [-1, 1], new PlannerState) at odometry pose and goal."""
        jax, jnp = _jax()
        ec = self.env.config
        (v, omega), new, _ = self.command(pose, goal_xy, pstate, key)
        a = jnp.stack([2.0 * v / ec.v_max - 1.0, omega / ec.omega_max])
        return jnp.clip(a, -1.0, 1.0), new

    def action(self, state, pstate: PlannerState, key):
        """(normalised action (2,), new PlannerState) for one env State (uses its pose and goal only)."""
        return self.action_at(state.info["pose"], state.info["goal_xy"], pstate, key)


class _CarryPlanner:
    """An env whose step takes (action, new planner state) and keeps the latter in info['planner'],
    so that run_episodes carries (and freezes at an episode's end) the planner state."""

    def __init__(self, env):
        self.env = env

    def step(self, state, action_and_pstate):
        action, pstate = action_and_pstate
        nxt = self.env.step(state, action)
        return nxt.replace(info={**nxt.info, "planner": pstate})


def rollout(env, planner: DWAPlanner, keys, max_steps: int, record_poses: bool = False,
            slots: int | None = None) -> dict:
    """One planner episode per key ((N, 2) keys, start/goal from env.reset(key)), no auto-reset.

    Returns per-episode 'outcome' (1 success, 2 collision, 3 time-out, 0 unfinished), 'steps',
    'path_length', 'return' (and the rest of envs.rollout.run_episodes' result); with
    record_poses also 'pose' (T, N, 3) and 'active' (T, N), the pose before each step. The
    laser noise of step t comes from fold_in(fold_in(key, 0x1A5E), t). `slots`: see
    envs.rollout.run_episodes (without record_poses)."""
    jax, _ = _jax()
    from envs.rollout import run_episodes  # start-up: gtrl --help imports this module

    env = env.unwrapped

    def begin(key):                 # the episode's planner state and laser-noise key ride in info
        state = env.reset(key)
        return state.replace(info={**state.info, "planner": planner.init(state),
                                   "laser_key": jax.random.fold_in(key, 0x1A5E)})

    def policy(state, t):
        k = jax.vmap(jax.random.fold_in)(state.info["laser_key"], t)
        a, pstate = jax.vmap(planner.action)(state, state.info["planner"], k)
        return (a, pstate), a

    record = (lambda state, _: {"pose": state.info["pose"]}) if record_poses else None
    return run_episodes(_CarryPlanner(env), keys, max_steps, policy, record, begin, slots)


PLANNERS = ("dwa",)

__all__ = ["PlannerConfig", "PlannerState", "DWAPlanner", "rollout", "PLANNERS",
           "LETHAL", "INSCRIBED"]
