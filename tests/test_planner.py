"""The classical baseline (envs/planner.py): its laser against hand-placed geometry, the costmap
and its inflation, DWA driving to a goal and around a wall, recovery when boxed in, vmap, and
`gtrl baseline` end to end. One small hand-built world serves every env test (one compile)."""
import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import make_env
from envs.planner import INSCRIBED, LETHAL, DWAPlanner, PlannerConfig
from envs.world import Box, Cylinder, World
from gtrl_common.errors import GTRLError

WALL = (0.8, 0.8, 0.8, 1.0)


def planner_world() -> World:
    """10 x 10 m room: a 3 m wall across x = 0 (y -1.5..1.5), a 0.1 m high box (below the
    laser) south-west, a tall cylinder west of the laser probe pose, and a pocket at (3, 3)
    open to the west whose inner faces are 0.3 m from a robot at (3, 3, yaw 0)."""
    boxes = (
        Box((-4.9, 0.0), (0.1, 5.0), 1.0, 0.0, WALL, "w"), Box((4.9, 0.0), (0.1, 5.0), 1.0, 0.0, WALL, "e"),
        Box((0.0, -4.9), (4.8, 0.1), 1.0, 0.0, WALL, "s"), Box((0.0, 4.9), (4.8, 0.1), 1.0, 0.0, WALL, "n"),
        Box((0.0, 0.0), (0.1, 1.5), 1.0, 0.0, WALL, "middle_wall"),
        Box((-2.0, -3.5), (0.3, 0.3), 0.1, 0.0, WALL, "low_box"),
        Box((3.7, 3.0), (0.1, 0.6), 1.0, 0.0, WALL, "pocket_front"),
        Box((3.0, 3.6), (0.6, 0.1), 1.0, 0.0, WALL, "pocket_left"),
        Box((3.0, 2.4), (0.6, 0.1), 1.0, 0.0, WALL, "pocket_right"),
    )
    cylinders = (Cylinder((-3.5, -2.0), 0.2, 0.5, WALL, "post"),)
    return World(name="planner_test", bounds=(-5.0, -5.0, 5.0, 5.0), boxes=boxes, cylinders=cylinders)


@pytest.fixture(scope="module")
def env():
    return make_env(planner_world(), image_width=16, image_height=12, max_steps=150)


@pytest.fixture(scope="module")
def planner(env):
    return DWAPlanner(env, PlannerConfig(laser_fov_deg=360.0, range_noise_std=0.0))


def _stepper(env, planner):
    # XLA's optimisation level 0: half the compile time, and these runs are short
    @functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
    def step(state, pstate, key):
        (v, w), new, info = planner.command(state.info["pose"], state.info["goal_xy"], pstate, key)
        a = jnp.stack([2.0 * v / env.config.v_max - 1.0, w / env.config.omega_max])
        return env.step(state, a), new, {"v": v, "omega": w, "recovering": info["recovering"],
                                         "any_admissible": info["any_admissible"]}
    return step


@pytest.fixture(scope="module")
def step(env, planner):
    return _stepper(env, planner)


def _drive(env, planner, step, pose, goal, steps):
    state = env.reset_to(jax.random.PRNGKey(0), jnp.array(pose), jnp.array(goal))
    pstate = planner.init(state)
    path = [np.asarray(state.info["pose"])]
    for t in range(steps):
        state, pstate, _ = step(state, pstate, jax.random.PRNGKey(t))
        path.append(np.asarray(state.info["pose"]))
        if float(state.done) > 0:
            break
    return state, np.array(path)


# ---------------------------------------------------------------------------------- laser
def test_laser_matches_the_geometry_and_misses_low_obstacles(env):
    noisy = DWAPlanner(env, PlannerConfig(laser_fov_deg=360.0, range_noise_std=0.01))
    exact = DWAPlanner(env, PlannerConfig(laser_fov_deg=360.0, range_noise_std=0.0))
    angles = exact.angles.astype(np.float64)
    # facing the middle wall (face x = -0.1) from x = -2: r = 1.9 / cos(a) while the hit lies on it
    r, valid = (np.asarray(v) for v in jax.jit(exact.scan)(jnp.array([-2.0, 0.0, 0.0])))
    on_wall = np.abs(1.9 * np.tan(angles)) < 1.4
    on_wall &= np.abs(angles) < 1.0
    assert on_wall.sum() > 50 and valid[on_wall].all()
    np.testing.assert_allclose(r[on_wall], 1.9 / np.cos(angles[on_wall]), atol=1e-3)
    rn, _ = jax.jit(noisy.scan)(jnp.array([-2.0, 0.0, 0.0]), jax.random.PRNGKey(3))
    err = np.asarray(rn)[on_wall] - 1.9 / np.cos(angles[on_wall])
    assert np.abs(err).max() < 5 * 0.01 and err.std() > 0.005          # noisy, within 5 sigma
    # facing south from (-2, -2): the 0.1 m box at y -3.8..-3.2 is below the 0.2 m laser plane,
    # so the beam ahead reaches the south wall (face y = -4.8); the post (r 0.2 at x -3.5) is seen
    r, valid = (np.asarray(v) for v in jax.jit(exact.scan)(jnp.array([-2.0, -2.0, -math.pi / 2])))
    ahead = np.argmin(np.abs(angles))
    assert valid[ahead] and r[ahead] == pytest.approx(2.8, abs=1e-3)
    west = np.argmin(np.abs(angles + math.pi / 2))        # robot's right = west
    assert valid[west] and r[west] == pytest.approx(1.3, abs=1e-3)


def test_laser_range_limits_and_field_of_view(env):
    p = DWAPlanner(env, PlannerConfig(laser_beams=9, laser_fov_deg=240.0, laser_max_range=1.5,
                                      range_noise_std=0.0))
    np.testing.assert_allclose(np.degrees(p.angles), np.linspace(-120, 120, 9), atol=1e-4)
    r, valid = (np.asarray(v) for v in p.scan(jnp.array([-2.0, 0.0, math.pi])))
    assert not valid.any() and np.all(r == 1.5)           # the west wall is 2.8 m away


# ---------------------------------------------------------------------------------- costmap
def test_costmap_marks_the_right_cells_and_inflates_them(planner):
    res = planner.cfg.costmap_resolution
    pts = jnp.array([[1.0, 0.0], [-2.02, 1.53], [9.0, 0.0]])          # the last lies outside
    cm = planner.costmap(pts, jnp.array([True, True, True]))
    occ = np.asarray(cm["occupied"])
    centers = np.asarray(planner.cell_centers())
    marked = centers[occ]
    assert len(marked) == 2
    for p in ([1.0, 0.0], [-2.02, 1.53]):
        assert np.min(np.max(np.abs(marked - np.array(p)), axis=-1)) <= 0.5 * res + 1e-6
    # distance map = brute-force distance from each cell centre to the nearest point itself
    inside = np.asarray(pts[:2])
    d_ref = np.min(np.linalg.norm(centers[:, :, None] - inside[None, None], axis=-1), axis=-1)
    dist = np.asarray(cm["distance"])
    cap = planner.window * res
    near = d_ref < cap
    np.testing.assert_allclose(dist[near], d_ref[near], atol=1e-5)
    assert np.all(dist[~near] >= cap - 1e-5)
    cost = np.asarray(cm["cost"])
    r_in = planner.inscribed + planner.cfg.inflation_margin
    assert np.all(cost[occ] == LETHAL)
    assert np.all(cost[~occ & (d_ref <= r_in - 1e-6)] == INSCRIBED)
    band = (d_ref > r_in + 1e-6) & (d_ref <= planner.cfg.inflation_radius - 1e-6)
    np.testing.assert_allclose(cost[band], 252 * np.exp(-planner.cfg.cost_scaling * (d_ref[band] - r_in)),
                               rtol=1e-4)
    assert np.all(cost[d_ref > planner.cfg.inflation_radius + 1e-6] == 0)
    # invalid points mark nothing
    assert not np.asarray(planner.costmap(pts, jnp.array([False, False, False]))["occupied"]).any()


def test_costmap_clearance_never_underestimates_and_is_close(planner):
    """Lookups use the held points' own positions (not their cells' centres): a 4 m wall of
    scan points at a slant, queried at random places, against brute force. The only error is
    that a cell keeps one point (the nearest to its centre): never nearer than the truth, and
    farther by at most half the spacing of the held points (< a cell)."""
    rng = np.random.default_rng(0)
    t = np.linspace(-2.0, 2.0, 160)
    pts = np.stack([0.7 + 0.6 * t, -0.4 + 0.8 * t], -1).astype(np.float32)
    lmap = planner.local_map(jnp.asarray(pts), jnp.ones(len(pts), bool))
    q = rng.uniform(-3.5, 3.5, (4000, 2)).astype(np.float32)
    ref = np.min(np.linalg.norm(q[:, None] - pts[None], axis=-1), axis=-1)
    got = np.asarray(jax.jit(planner.lookup)(lmap, jnp.asarray(q)))
    near = ref < planner.window * planner.cfg.costmap_resolution - 0.05
    err = got[near] - ref[near]
    res = planner.cfg.costmap_resolution
    assert err.min() > -1e-5 and err.max() < res and err.mean() < 0.1 * res


def test_cost_to_go_is_the_straight_line_in_the_open_and_goes_round_a_seen_wall(planner):
    field_fn = jax.jit(lambda pts, valid, goal: planner.field_at(
        planner.goal_field(planner.local_map(pts, valid), goal), jnp.zeros((1, 2)))[0])
    pts = jnp.stack([jnp.full(81, 1.5), jnp.linspace(-2.0, 2.0, 81)], -1)     # a 4 m wall at x = 1.5
    none, wall = jnp.zeros(81, bool), jnp.ones(81, bool)
    for goal in ([3.0, 0.0], [10.0, 0.0], [0.0, -2.5]):                      # inside and outside the map
        d = float(np.hypot(*goal))
        assert float(field_fn(pts, none, jnp.array(goal))) == pytest.approx(d, abs=0.15)
    # behind the wall: at least the way round one of its ends (2 m + half the footprint away)
    around = math.hypot(1.5, 2.2) + math.hypot(1.5, 2.2)
    assert float(field_fn(pts, wall, jnp.array([3.0, 0.0]))) >= around - 0.2
    assert float(field_fn(pts, wall, jnp.array([0.0, -2.5]))) == pytest.approx(2.5, abs=0.15)


def test_bad_config_is_a_clear_error(env):
    with pytest.raises(GTRLError, match="laser_beams"):
        PlannerConfig(laser_beams=0)
    with pytest.raises(GTRLError, match="laser_min_range"):
        PlannerConfig(laser_min_range=9.0)
    with pytest.raises(GTRLError, match="recovery_side"):
        PlannerConfig(recovery_side="left")
    with pytest.raises(GTRLError, match="PlannerConfig"):
        DWAPlanner(env, cfg={"laser_beams": 10})
    with pytest.raises(GTRLError, match="laser_forward"):
        DWAPlanner(env, PlannerConfig(laser_forward=0.5))


# ---------------------------------------------------------------------------------- DWA
@pytest.mark.slow                        # compiles the whole planner step (~30 s)
def test_dwa_drives_to_an_open_goal(env, planner, step):
    state, path = _drive(env, planner, step, [-3.5, -1.0, 0.0], [-1.2, 3.0], 60)
    assert float(state.info["success"]) == 1.0 and float(state.info["collision"]) == 0.0
    assert len(path) < 35                      # 4.1 m to the goal circle at <= 1 m/s: >= 21 steps


@pytest.mark.slow                        # compiles the whole planner step (~30 s)
def test_dwa_goes_around_a_wall_between_robot_and_goal(env, planner, step):
    state, path = _drive(env, planner, step, [-2.0, 0.2, 0.0], [2.0, 0.2], 150)
    assert float(state.info["success"]) == 1.0 and float(state.info["collision"]) == 0.0
    # it went round an end of the wall (|y| > 1.5 where it crossed x = 0), never through it
    cross = np.argmax(path[:, 0] > 0)
    assert cross > 0 and abs(path[cross, 1]) > 1.5
    assert float(env.clearance(jnp.asarray(path)).min()) >= env.config.collision_margin


@pytest.mark.slow                        # compiles the whole planner command (~17 s)
def test_action_is_the_normalised_inverse_of_env_command(env, planner):
    state = env.reset_to(jax.random.PRNGKey(0), jnp.array([-3.5, -1.0, 0.3]), jnp.array([-1.2, 3.0]))
    pstate = planner.init(state)

    @jax.jit                            # one compilation for both calls (eagerly: ~30 s)
    def both(state, pstate, key):
        (v, w), _, _ = planner.command(state.info["pose"], state.info["goal_xy"], pstate, key)
        a, new = planner.action(state, pstate, key)
        return v, w, a, new

    v, w, a, new = both(state, pstate, jax.random.PRNGKey(1))
    assert a.shape == (2,) and bool(jnp.all(jnp.abs(a) <= 1.0))
    np.testing.assert_allclose(jnp.stack(env.command(a)), jnp.stack([v, w]), atol=1e-5)
    assert float(new.v) == pytest.approx(float(v)) and 0 <= float(v) <= planner.cfg.acc_v * env.config.dt + 1e-6


# ---------------------------------------------------------------------------------- recovery
@pytest.mark.slow                        # compiles the whole planner step (~30 s)
def test_recovery_turns_in_place_when_boxed_in(env):
    """In the pocket (0.3 m clearance ahead and aside) every forward arc and every turn of the
    horizon (>= 0.5 rad/s for 1.6 s: the corners sweep 0.36 m) breaks the 0.2 m margin, so
    nothing is admissible: the robot turns in place (one step of it keeps the hard floor)."""
    boxed = DWAPlanner(env, PlannerConfig(laser_fov_deg=360.0, range_noise_std=0.0, safety_margin=0.2,
                                          acc_v=5.0, min_omega=0.5, memory_scans=0))
    step = _stepper(env, boxed)
    state = env.reset_to(jax.random.PRNGKey(0), jnp.array([3.0, 3.0, 0.0]), jnp.array([4.2, -3.0]))
    pstate = boxed.init(state)
    p0 = np.asarray(state.info["pose"])
    yaws = []
    for t in range(3):
        state, pstate, out = step(state, pstate, jax.random.PRNGKey(t))
        if t == 0:
            assert not bool(out["any_admissible"])
        assert bool(out["recovering"]) and float(out["v"]) == 0.0
        assert abs(float(out["omega"])) == pytest.approx(env.config.omega_max)
        yaws.append(float(state.info["pose"][2]))
    assert float(state.info["collision"]) == 0.0
    np.testing.assert_allclose(np.asarray(state.info["pose"])[:2], p0[:2], atol=1e-4)
    assert abs(yaws[-1] - p0[2]) > 0.5                  # it turned (3 x 0.2 s at pi/2 rad/s)


# ---------------------------------------------------------------------------------- vmap
@pytest.mark.slow                        # compiles the whole planner step (~30 s)
def test_vmap_over_two_envs_matches_one_by_one(env, planner):
    poses = jnp.array([[-3.5, -1.0, 0.0], [-2.0, 0.2, 0.5]])
    goals = jnp.array([[-1.2, 3.0], [2.0, 0.2]])
    states = [env.reset_to(jax.random.PRNGKey(i), poses[i], goals[i]) for i in range(2)]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    pst = jax.vmap(planner.init)(batch)
    a, new = jax.jit(jax.vmap(planner.action))(batch, pst, keys)
    assert a.shape == (2, 2) and new.memory.shape == (2, planner.cfg.memory_scans, planner.cfg.laser_beams, 2)
    one = jax.jit(lambda s, k: planner.action(s, planner.init(s), k))
    for i in range(2):
        ai, ni = one(states[i], keys[i])
        np.testing.assert_allclose(a[i], ai, atol=1e-5)
        np.testing.assert_allclose(new.memory[i], ni.memory, atol=1e-5)


# ---------------------------------------------------------------------------------- CLI
@pytest.mark.slow
def test_gtrl_baseline_writes_json(tmp_path, capsys):
    from cli import main as cli

    out = tmp_path / "b.json"
    code = cli.main(["baseline", "--planner", "dwa", "--world", "open_room", "--eval-seeds", "1",
                     "--episodes", "4", "--json", str(out), "--fast-compile",
                     "--env.goal-min-distance", "1.0", "--env.goal-max-distance", "3.0",
                     "--env.max-steps", "40"])
    assert code == 0
    res = json.loads(out.read_text())
    assert res["world"] == "open_room" and res["num_seeds"] == 1 and res["episodes_per_seed"] == 4
    assert set(res["summary"]) >= {"success", "collision", "timeout"} and len(res["per_seed"]) == 1
    assert res["planner"] == "dwa" and res["planner_config"]["costmap_size"] == 8.0
    assert len(res["paths"]) == 4
    for path, start in zip(res["paths"], res["start_pose"]):     # each path starts at its start
        assert 2 <= len(path) <= 41 and np.allclose(path[0], start, atol=1e-3)
    png = out.with_suffix(".png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    printed = capsys.readouterr().out
    assert "success" in printed and "wrote" in printed


@pytest.mark.parametrize("argv,message", [
    (["--eval-seeds", "0"], "--eval-seeds, --episodes and --batch must be >= 1"),
    (["--planner.laser-beams", "0"], "laser_beams must be an integer >= 1"),
    (["--planner.recovery-side", "left"], "invalid choice"),
    (["--world", "no_such_world"], "neither a built-in world"),
    (["--json", "/no/such/dir/x.json"], "does not exist"),
])
def test_gtrl_baseline_bad_flags_exit_2_with_one_line(argv, message, capsys):
    from cli import main as cli

    try:
        code = cli.main(["baseline", *argv])
    except SystemExit as e:                         # argparse's own errors (choices)
        code = e.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "Traceback" not in err
    if "invalid choice" not in message:
        assert len(err.splitlines()) == 1, err


@pytest.mark.slow                        # compiles two planner rollouts (~20 s)
def test_a_queue_of_few_envs_runs_the_same_planner_episodes_as_all_at_once():
    # laser noise on: each episode's noise key and step index must follow it into its env
    from envs.planner import rollout
    from eval import protocol
    from gtrl_jax.compile_options import fast_compile_options

    env = make_env(planner_world(), image_width=16, image_height=12, max_steps=25,
                   goal_min_distance=0.8, goal_max_distance=2.0)
    small = DWAPlanner(env, PlannerConfig(laser_beams=60, memory_scans=2, v_samples=3,
                                          omega_samples=5, goal_metric="euclidean"))
    keys = protocol.evaluation_keys("planner_test", 2, 4).reshape(-1, 2)
    run = jax.jit(lambda k, slots: rollout(env, small, k, 25, slots=slots), static_argnums=1,
                  **fast_compile_options(True))
    everyone, queued = (jax.tree_util.tree_map(np.asarray, run(keys, s)) for s in (None, 3))
    assert len(set(everyone["steps"].tolist())) > 1
    for k in ("outcome", "steps", "unfinished"):
        np.testing.assert_array_equal(everyone[k], queued[k], err_msg=k)
    for k in ("return", "path_length", "start_pose", "goal_xy"):
        np.testing.assert_allclose(everyone[k], queued[k], rtol=1e-4, atol=1e-4, err_msg=k)
