"""NavEnv: goal state and reward arithmetic, config errors, stepping, collisions, vmap, auto-reset."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from env_fixtures import THIN_WALL, boxes_only, env_world, footprint_points, points_inside_world
from envs import AutoReset, EnvConfig, make_env
from envs.reward import goal_state, reward, wrap_angle
from gtrl_common.errors import GTRLError

T = 25  # steps per single-env rollout (one compilation)


# ----------------------------------------------------------------------------- pure functions

def test_goal_state_hand_computed():
    # goal 5 m away at bearing atan2(4, 3) = 53.13 deg; robot heading 90 deg
    g = np.asarray(goal_state(jnp.array([1.0, 2.0, math.pi / 2]), jnp.array([4.0, 6.0]), 15.0))
    np.testing.assert_allclose(g, [5 / 15, (math.atan2(4, 3) - math.pi / 2) / math.pi], atol=1e-6)
    assert g.dtype == np.float32
    far = goal_state(jnp.array([0.0, 0.0, 0.0]), jnp.array([30.0, 0.0]), 15.0)
    np.testing.assert_allclose(np.asarray(far), [1.0, 0.0], atol=1e-7)  # d_hat saturates at 1


def test_heading_wraps_to_minus_pi_pi():
    # heading 3.0 rad, goal at bearing -3.0 rad: the raw difference -6.0 wraps to 2 pi - 6
    g = goal_state(jnp.array([0.0, 0.0, 3.0]), jnp.array([math.cos(-3.0), math.sin(-3.0)]), 15.0)
    assert float(g[1]) == pytest.approx((2 * math.pi - 6.0) / math.pi, abs=1e-5)
    g = goal_state(jnp.array([0.0, 0.0, -3.0]), jnp.array([math.cos(3.0), math.sin(3.0)]), 15.0)
    assert float(g[1]) == pytest.approx(-(2 * math.pi - 6.0) / math.pi, abs=1e-5)
    np.testing.assert_allclose(np.asarray(wrap_angle(jnp.array([7.0, -7.0, math.pi / 3]))),
                               [7 - 2 * math.pi, -7 + 2 * math.pi, math.pi / 3], atol=1e-5)
    assert abs(float(goal_state(jnp.zeros(3), jnp.array([-2.0, 0.0]))[1])) == pytest.approx(1.0)


def test_reward_hand_computed():
    cfg = EnvConfig(smoothness_weight=0.25)
    r, terms = reward(5.0, 4.8, 0.5, -1.0, 0.5, False, False, cfg)
    # r_h = 20 * 0.2 = 4; r_a = 0.5 - 0.5 * 1 = 0; r_s = -0.25 * 1.5
    assert float(terms["r_h"]) == pytest.approx(4.0, abs=1e-5)
    assert float(terms["r_a"]) == pytest.approx(0.0, abs=1e-6)
    assert float(r) == pytest.approx(4.0 - 0.375, abs=1e-5)
    r, _ = reward(1.0, 0.45, 1.0, 0.0, 0.0, True, False, EnvConfig())
    assert float(r) == pytest.approx(20 * 0.55 + 1.0 + 100.0, abs=1e-4)
    r, _ = reward(1.0, 1.0, 0.0, math.pi / 2, 0.0, False, True, EnvConfig())
    assert float(r) == pytest.approx(-0.5 * math.pi / 2 - 100.0, abs=1e-4)


@pytest.mark.parametrize("field, value, message", [
    ("channels", 2, "channels"), ("image_width", 0, "image_width"), ("fov_deg", 0.0, "fov_deg"),
    ("raycaster", "optix", "raycaster"), ("goal_min_distance", 20.0, "goal_max_distance"),
    ("camera_forward", 0.5, "inside the footprint"), ("start_clearance", 0.01, "collision_margin"),
    ("max_steps", 0, "max_steps"), ("image_noise_std", -0.1, "image_noise_std"),
    ("physics", "brax", "physics"),
    ("dt", float("nan"), "finite"), ("frames", 1.5, "frames"), ("bogus_field", 1, "unknown EnvConfig"),
])
def test_bad_config_values_raise(field, value, message):
    with pytest.raises(GTRLError, match=message):
        make_env(env_world(), **{field: value})


def test_world_too_small_for_the_goal_range():
    with pytest.raises(GTRLError, match="start/goal pair"):
        make_env(env_world(), goal_min_distance=30.0, goal_max_distance=40.0, image_width=8, image_height=6)


# ----------------------------------------------------------------------------- compiled env

@pytest.fixture(scope="module")
def sim():
    env = make_env(env_world(), image_width=16, image_height=12)

    def rollout(state, actions):
        def body(s, a):
            s = env.step(s, a)
            return s, (s.info["pose"], s.info["collision"], s.info["success"], s.info["truncation"],
                       s.done, s.reward, s.metrics["clearance"], s.obs["image"])
        return jax.lax.scan(body, state, actions)

    auto = AutoReset(env)

    def batch_rollout(states, actions):
        def body(s, a):
            s = jax.vmap(auto.step)(s, a)
            return s, (s.info["goal_xy"], s.info["pose"], s.done, s.info["truncation"],
                       s.info["steps"], s.obs["image"])
        return jax.lax.scan(body, states, actions)

    return dict(env=env, reset=jax.jit(env.reset), reset_to=jax.jit(env.reset_to),
                rollout=jax.jit(rollout), batch_reset=jax.jit(jax.vmap(env.reset)),
                batch_rollout=jax.jit(batch_rollout))


def test_command_mapping(sim):
    env = sim["env"]
    v, w = env.command(jnp.array([[-1.0, 1.0], [1.0, -1.0], [0.0, 0.5], [3.0, -7.0]]))
    np.testing.assert_allclose(np.asarray(v), [0.0, 1.0, 0.5, 1.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(w), [math.pi / 2, -math.pi / 2, math.pi / 4, -math.pi / 2], atol=1e-6)
    assert env.action_size == 2 and env.observation_size == {"image": (12, 16, 12), "goal": (2,)}


def test_reset_shapes_dtypes_and_sampling(sim):
    env, cfg = sim["env"], sim["env"].config
    states = sim["batch_reset"](jax.random.split(jax.random.key(0), 16))
    img = np.asarray(states.obs["image"])
    assert img.shape == (16, 12, 16, 12) and img.dtype == np.uint8
    assert states.obs["goal"].shape == (16, 2) and states.obs["goal"].dtype == jnp.float32
    assert states.reward.dtype == jnp.float32 and states.done.dtype == jnp.float32
    for k in range(1, 4):  # reset repeats the first frame
        np.testing.assert_array_equal(img[..., 3 * k:3 * k + 3], img[..., :3])
    poses, goals = np.asarray(states.info["pose"]), np.asarray(states.info["goal_xy"])
    assert len({tuple(p) for p in poses.round(3)}) == 16  # all different
    assert (np.asarray(env.clearance(poses)) >= cfg.start_clearance - 1e-5).all()
    dist = np.linalg.norm(goals - poses[:, :2], axis=1)
    assert ((dist >= cfg.goal_min_distance - 1e-4) & (dist <= cfg.goal_max_distance + 1e-4)).all()
    from envs.collision import point_clearance
    assert (np.asarray(point_clearance(env.arrays, goals[:, 0], goals[:, 1])) >= cfg.goal_clearance - 1e-4).all()
    np.testing.assert_allclose(np.asarray(states.pipeline_state.qpos), poses, atol=1e-6)
    assert set(states.info) >= {"pose", "goal_xy", "success", "collision", "truncation", "steps"}


def test_straight_command_moves_v_dt_and_stacks_frames(sim):
    # free corridor along +x at y = 4 in the test world; goal far ahead
    state = sim["reset_to"](jax.random.key(1), jnp.array([-4.0, -4.2, 0.0]), jnp.array([4.0, -4.2]))
    actions = jnp.tile(jnp.array([[0.0, 0.0]]), (T, 1))  # v = 0.5 m/s, omega = 0
    final, (poses, coll, succ, trunc, done, rew, clear, images) = sim["rollout"](state, actions)
    poses = np.asarray(poses)
    step1 = poses[0, 0] - (-4.0)
    assert step1 == pytest.approx(0.5 * 0.2, rel=1e-3)                      # v * dt from rest
    assert poses[5, 0] - poses[4, 0] == pytest.approx(0.5 * 0.2, rel=0.005)  # steady state
    assert np.abs(poses[:10, 1] + 4.2).max() < 1e-4 and np.abs(poses[:10, 2]).max() < 1e-5
    assert float(rew[1]) == pytest.approx(20 * 0.1 + 0.5, rel=0.01)          # progress + speed
    imgs = np.asarray(images)
    np.testing.assert_array_equal(imgs[1][..., :9], imgs[0][..., 3:])       # stack shifts, newest last
    assert not np.array_equal(imgs[1][..., 9:], imgs[0][..., 9:])
    # pixel noise comes from the state's key: same key, same frame; another key, another frame
    again = sim["reset_to"](jax.random.key(1), jnp.array([-4.0, -4.2, 0.0]), jnp.array([4.0, -4.2]))
    other = sim["reset_to"](jax.random.key(2), jnp.array([-4.0, -4.2, 0.0]), jnp.array([4.0, -4.2]))
    np.testing.assert_array_equal(np.asarray(again.obs["image"]), np.asarray(state.obs["image"]))
    assert not np.array_equal(np.asarray(other.obs["image"]), np.asarray(state.obs["image"]))


def test_thin_wall_collision_stops_before_the_wall(sim):
    env = sim["env"]
    state = sim["reset_to"](jax.random.key(3), jnp.array([0.0, -2.3, math.pi / 2]), jnp.array([0.0, 3.0]))
    actions = jnp.tile(jnp.array([[1.0, 0.0]]), (T, 1))  # full speed at the wall
    _, (poses, coll, succ, trunc, done, rew, clear, _) = sim["rollout"](state, actions)
    poses, coll = np.asarray(poses), np.asarray(coll)
    first = int(np.argmax(coll > 0))
    assert coll.any() and first <= 5
    assert float(done[first]) == 1.0 and float(trunc[first]) == 0.0 and float(succ[first]) == 0.0
    d = np.linalg.norm(poses[:, :2] - np.array([0.0, 3.0]), axis=1)
    assert float(rew[first]) == pytest.approx(20 * (d[first - 1] - d[first]) + 1.0 - 100.0, abs=1e-3)
    wall_face = THIN_WALL.center[1] - THIN_WALL.half_size[1]
    assert (poses[:, 1] + 0.3 < wall_face).all()  # front edge never passes the wall's near face
    assert (np.asarray(clear) >= env.config.collision_margin - 1e-5).all()


def test_success_and_truncation(sim):
    state = sim["reset_to"](jax.random.key(4), jnp.array([-4.0, -4.2, 0.0]), jnp.array([-3.4, -4.2]))
    actions = jnp.tile(jnp.array([[1.0, 0.0]]), (T, 1))
    _, (_, coll, succ, trunc, done, rew, _, _) = sim["rollout"](state, actions)
    first = int(np.argmax(np.asarray(succ) > 0))
    assert float(succ[first]) == 1.0 and float(done[first]) == 1.0 and float(rew[first]) > 100.0
    assert float(coll[first]) == 0.0
    # time-out: a truncation, neither success nor collision
    state = sim["reset_to"](jax.random.key(5), jnp.array([-4.0, -4.2, 0.0]), jnp.array([4.0, -4.2]))
    state = state.replace(info={**state.info, "steps": jnp.int32(state.info["steps"] + 199)})
    _, (_, coll, succ, trunc, done, _, _, _) = sim["rollout"](state, jnp.zeros((T, 2)))
    assert (float(trunc[0]), float(done[0]), float(succ[0]), float(coll[0])) == (1.0, 1.0, 0.0, 0.0)


@settings(max_examples=6, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2 ** 31 - 1),
       actions=st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), min_size=T, max_size=T))
def test_robot_never_inside_obstacles(sim, seed, actions):
    env = sim["env"]
    state = sim["reset"](jax.random.key(seed))
    # bias towards driving forward so that walls are actually reached
    a = np.asarray(actions, np.float32) * np.array([0.5, 1.0], np.float32) + np.array([0.5, 0.0], np.float32)
    _, (poses, coll, _, _, done, rew, clear, images) = sim["rollout"](state, jnp.asarray(a))
    poses = np.asarray(poses)
    assert np.isfinite(poses).all() and np.isfinite(np.asarray(rew)).all()
    assert (np.asarray(clear) >= env.config.collision_margin - 1e-5).all()
    for pose in poses:  # brute force: no footprint point lies inside an obstacle
        pts = footprint_points(pose, env.config.footprint_length, env.config.footprint_width)
        assert not points_inside_world(env.world, pts).any()
    assert (np.asarray(done)[np.asarray(coll) > 0] == 1).all()


@pytest.mark.slow
def test_vmap_and_auto_reset_draws_new_goals(sim):
    env = sim["env"]
    n = 6
    states = sim["batch_reset"](jax.random.split(jax.random.key(7), n))
    # make every episode time out after 3 steps, env 0 a step earlier
    steps = jnp.full((n,), env.config.max_steps - 3, jnp.int32).at[0].add(1)
    states = states.replace(info={**states.info, "steps": steps})
    actions = jnp.tile(jnp.array([-1.0, 0.0]), (6, n, 1))  # stand still: only time-outs end episodes
    final, (goals, poses, done, trunc, steps, images) = sim["batch_rollout"](states, actions)
    goals, done, steps, images = map(np.asarray, (goals, done, steps, images))
    old_goals = np.asarray(states.info["goal_xy"])
    assert done[1, 0] == 1 and done[2, 1:].all() and done[2, 0] == 0   # env 0 ends one step earlier
    assert np.asarray(trunc)[2, 1:].all()
    new = goals[2]
    assert not np.isclose(new, old_goals).all(axis=1).any()           # every env got a new goal
    assert len({tuple(g) for g in new.round(3)}) == n                 # and they differ
    assert (steps[2, 1:] == 0).all() and (steps[3, 1:] == 1).all()
    for k in range(1, 4):  # the first obs of the new episode repeats its first frame
        np.testing.assert_array_equal(images[2, 1:, ..., 3 * k:3 * k + 3], images[2, 1:, ..., :3])
    dist = np.linalg.norm(new - np.asarray(poses)[2, :, :2], axis=1)
    assert (dist >= env.config.goal_min_distance - 1e-4).all()
    assert (np.asarray(env.clearance(np.asarray(poses)[2])) >= env.config.start_clearance - 1e-5).all()


def test_map_where_computes_the_chosen_rows_only():
    from envs.wrappers import map_where
    calls = []
    xs = {"a": jnp.arange(10.0), "b": jnp.arange(20.0).reshape(10, 2)}
    where = jnp.array([0, 1, 0, 0, 1, 1, 0, 1, 0, 1], bool)

    def fn(x):
        jax.debug.callback(lambda v: calls.append(float(v)), x["a"])   # one call per computed row
        return x["a"] * 2.0, x["b"].sum()

    for chunk in (1, 2, 3, 10):
        calls.clear()
        a, b = jax.jit(lambda x, w, c=chunk: map_where(fn, x, w, c))(xs, where)
        jax.effects_barrier()
        np.testing.assert_array_equal(a, np.where(where, 2.0 * np.arange(10.0), 0.0))
        np.testing.assert_array_equal(b, np.where(where, np.arange(20.0).reshape(10, 2).sum(1), 0.0))
        real = [c for c in calls if c in (1.0, 4.0, 5.0, 7.0, 9.0)]
        assert sorted(set(real)) == [1.0, 4.0, 5.0, 7.0, 9.0]
        assert len(calls) == -(-5 // chunk) * chunk          # whole passes over the chosen rows
    calls.clear()
    a, _ = jax.jit(lambda x, w: map_where(fn, x, w))(xs, jnp.zeros(10, bool))
    jax.effects_barrier()
    assert calls == [] and not np.asarray(a).any()           # nothing ended: no pass at all


@pytest.mark.parametrize("extra", [{}, {"pedestrians": 3, "randomization.remove_p": 0.2,
                                       "randomization.light_deg": 20.0}],
                         ids=["plain", "dr+pedestrians"])
def test_batched_autoreset_equals_the_per_env_step(extra):
    """The batched step (new episodes drawn only where one ended) gives the per-env AutoReset's
    numbers: same starts, goals, looks, pedestrians, images (integers and keys exactly, floats to
    float32 rounding: the two are different programs, which XLA may fuse differently)."""
    import functools
    from envs.wrappers import autoreset_step, batched_autoreset_step
    env = make_env(env_world(), image_width=8, image_height=6, max_steps=6, **extra)
    n = 12
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(3), n))
    actions = jax.random.uniform(jax.random.key(4), (16, n, 2), minval=-1.0, maxval=1.0)

    def roll(step):
        def body(s, a):
            new, tr, final = step(s, a)
            return new, (new, tr.done, final["pose"])
        return jax.jit(lambda s: jax.lax.scan(body, s, actions))(states)

    per_env = roll(jax.vmap(functools.partial(autoreset_step, env)))
    batched = roll(functools.partial(batched_autoreset_step, env, chunk=2))
    assert int(per_env[1][1].sum()) > n                      # episodes ended, several per step
    data = lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
    for x, y in zip(jax.tree_util.tree_leaves(per_env), jax.tree_util.tree_leaves(batched)):
        if jnp.issubdtype(x.dtype, jnp.floating):     # a wrong draw is off by far more
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6)
        else:
            np.testing.assert_array_equal(data(x), data(y))


def test_a_non_finite_action_is_a_flagged_stop_and_the_episode_still_ends():
    """NaN/inf actions (a diverged policy) must never leave the valid state space: each is
    executed as zero velocity and flagged in info["bad_action"]; pose and reward stay finite,
    and the episode is truncated at max_steps as ever (it never ended with a NaN pose). With
    actuation latency on, the last command stays finite too."""
    env = make_env(env_world(), image_width=8, image_height=6, max_steps=6,
                   randomization={"latency_p": 0.5, "v_scale": (0.8, 1.2)})
    nan, inf = math.nan, math.inf
    bad_actions = jnp.array([[nan, nan], [nan, 0.5], [0.3, inf], [-inf, 0.0], [nan, nan],
                             [nan, nan], [nan, nan]], jnp.float32)

    @jax.jit
    def roll(state, actions):
        def body(s, a):
            s = env.step(s, a)
            return s, (s.info["pose"], s.reward, s.done, s.info["truncation"], s.info["bad_action"])
        return jax.lax.scan(body, state, actions)[1]

    state = jax.jit(env.reset)(jax.random.key(11))
    assert float(state.info["bad_action"]) == 0.0
    poses, rewards, done, trunc, bad = (np.asarray(x) for x in roll(state, bad_actions))
    assert np.isfinite(poses).all() and np.isfinite(rewards).all()
    np.testing.assert_array_equal(bad, 1.0)
    assert int(np.argmax(done > 0)) == env.config.max_steps - 1 and trunc[-2] == 1.0
    # exactly the stop command a = (-1, 0): the robot stays where it started
    stop = roll(state, jnp.tile(jnp.array([-1.0, 0.0]), (len(bad_actions), 1)))
    np.testing.assert_array_equal(poses, stop[0])
    np.testing.assert_array_equal(rewards, stop[1])
    np.testing.assert_allclose(poses, np.tile(np.asarray(state.info["pose"]), (len(poses), 1)),
                               atol=1e-6)
    np.testing.assert_array_equal(stop[4], 0.0)              # finite actions are not flagged


@pytest.mark.slow                        # the mjx caster's env compile (~6 s); test_raycast checks the casters
def test_mjx_raycaster_env_matches_analytic_on_boxes():
    world = boxes_only(env_world())
    pose, goal = jnp.array([-4.0, -4.2, 0.4]), jnp.array([4.0, -4.2])
    images = []
    for caster in ("analytic", "mjx"):
        env = make_env(world, image_width=16, image_height=12, image_noise_std=0.0, raycaster=caster)
        images.append(np.asarray(jax.jit(env.reset_to)(jax.random.key(0), pose, goal).obs["image"]).astype(int))
    diff = np.abs(images[0] - images[1])
    assert diff.max() <= 2 and (diff == 0).mean() > 0.98


def test_envs_of_one_world_and_footprint_share_their_free_space_grid():
    """The sampler's host-side grids are built once per world and footprint (read-only), and
    a different footprint or clearance gets its own."""
    a, b = make_env("lab", image_width=8, image_height=6), make_env("lab", max_steps=7)
    assert a.sampler.start_cells is not b.sampler.start_cells           # own device arrays
    from envs.sampling import _free_space
    hits = _free_space.cache_info().hits
    c = make_env("lab", footprint_width=0.5)
    assert _free_space.cache_info().hits == hits                         # a new footprint: built
    np.testing.assert_array_equal(a.sampler.goal_cells, b.sampler.goal_cells)
    assert c.sampler.start_cells.shape[0] < a.sampler.start_cells.shape[0]   # wider: fewer
    make_env("lab", footprint_width=0.5, image_width=8)
    assert _free_space.cache_info().hits == hits + 1
    grid = _free_space(a.world, *(getattr(a.config, f) for f in (
        "footprint_length", "footprint_width", "collision_margin", "start_clearance",
        "goal_clearance", "goal_min_distance", "goal_max_distance")))
    with pytest.raises(ValueError):
        grid[0][0] = 0.0                                                  # shared: read-only


def test_reset_to_checks_concrete_poses_and_goals():
    env = make_env("lab", image_width=8, image_height=6)
    key = jax.random.key(0)
    with pytest.raises(GTRLError, match="inside an obstacle"):
        env.reset_to(key, jnp.array([0.0, 0.0, 0.0]), jnp.array([3.0, 2.0]))   # the island
    with pytest.raises(GTRLError, match="lies outside world"):
        env.reset_to(key, jnp.array([-5.5, -2.5, 0.0]), jnp.array([100.0, 2.0]))
    with pytest.raises(GTRLError, match="not finite"):
        env.check_episode([np.nan, 0.0, 0.0], [3.0, 2.0])
    env.check_episode([-5.5, -2.5, 0.0], [3.0, 2.0])          # free start, free goal
    # under jit nothing can be checked: no error (the caller checks on the host first)
    jax.eval_shape(lambda p, g: env.reset_to(key, p, g).obs, jnp.zeros(3), jnp.array([100.0, 2.0]))


def test_closed_form_physics_equals_mjx_step():
    """config.physics='closed_form' (the default) against mjx.step, the reference: one substep
    from random states and controls (qpos, qvel, ctrl, time), then 30 steps of 16 envs with
    random actions through walls (the same poses to float32 rounding, the same flags)."""
    from envs.mjx_import import mjx
    world = env_world()
    kw = dict(image_width=8, image_height=6, image_noise_std=0.0, physics_substeps=2)
    closed, ref = make_env(world, **kw), make_env(world, physics="mjx", **kw)
    assert make_env(world, image_width=8, image_height=6).config.physics == "closed_form"
    mjx_step = jax.jit(lambda d, c: mjx.step(ref.mjx_model, d.replace(ctrl=c)))
    integrate = jax.jit(closed.integrate)
    rng = np.random.default_rng(0)
    d0 = closed.data_at(jnp.asarray([1.0, -2.0, 0.3]))
    for _ in range(5):
        d = d0.replace(qpos=jnp.asarray(rng.uniform(-3, 3, 3), jnp.float32),
                       qvel=jnp.asarray(rng.uniform(-2, 2, 3), jnp.float32),
                       time=jnp.float32(rng.uniform(0, 9)))
        ctrl = jnp.asarray(rng.uniform(-2, 2, 3), jnp.float32)
        a, b = integrate(d, ctrl), mjx_step(d, ctrl)
        for field in ("qpos", "qvel", "ctrl", "time"):
            np.testing.assert_allclose(np.asarray(getattr(a, field)), np.asarray(getattr(b, field)),
                                       rtol=1e-6, atol=1e-6, err_msg=field)

    def rollout(env, keys, actions):
        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, (s.info["pose"], s.info["collision"], s.done, s.reward)
        return jax.lax.scan(body, jax.vmap(env.reset)(keys), actions)[1]

    keys = jax.random.split(jax.random.key(3), 16)
    actions = jax.random.uniform(jax.random.key(4), (30, 16, 2), minval=-1.0, maxval=1.0)
    actions = actions.at[..., 0].set(1.0)          # full speed: many runs end at a wall
    (pa, ca, da, ra), (pb, cb, db, rb) = (jax.jit(rollout, static_argnums=0)(e, keys, actions)
                                          for e in (closed, ref))
    assert float(ca.sum()) > 3                     # collisions were part of it
    np.testing.assert_array_equal(np.asarray(ca), np.asarray(cb))
    np.testing.assert_array_equal(np.asarray(da), np.asarray(db))
    np.testing.assert_allclose(np.asarray(pa), np.asarray(pb), atol=2e-5)
    np.testing.assert_allclose(np.asarray(ra), np.asarray(rb), atol=2e-4)
