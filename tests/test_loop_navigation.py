"""The loop experiment (eval/loop_navigation.py): its bookkeeping on a hand-made trajectory, the
routes, and end-to-end loops in the office at 16 x 12 pixels with the expert, a policy that
drives straight on (into walls), one that stands still (every leg fails) and one that homes on
the goal state of its observation.

Each compile takes tens of seconds on a CPU, so the end-to-end tests (marked slow) share them:
one run whose repetitions use different policies serves most tests, and they use one physics
substep (FAST); only the route checks compile the default physics the real evaluation runs."""
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from envs import make_env
from envs.collision import footprint_clearance
from envs.expert import Expert
from envs.reward import goal_state
from eval import loop_navigation as ln
from gtrl_common.errors import GTRLError
from gtrl_common.atomic import umask_mode
from gtrl_jax.compile_options import fast_compile_options

SMALL = dict(image_width=16, image_height=12)
# one physics substep per control step compiles 3x faster than the default 4; the mechanics
# tests use it, the route checks keep the default physics the real evaluation runs
FAST = dict(SMALL, physics_substeps=1)
DT = 0.5


def clearance(env, poses):
    """Footprint clearance on the host (numpy: eager jax would dispatch op by op)."""
    cfg = env.config
    return np.asarray(footprint_clearance(env.arrays, np.asarray(poses, np.float64),
                                          cfg.footprint_length, cfg.footprint_width, xp=np))


def scripted_records():
    """Two repetitions, two goals, dt = 0.5 (the expected numbers are worked out in the tests).

    rep 0: drives 2 m to goal 1 in 2 steps; in leg 2 it collides after 1 m and is put back
    0.5 m, then drives 1 m more to goal 2 (2 steps, 2 m driven, 1 collision).
    rep 1: leg 1 times out after 2 steps (0.5 m driven) and is carried to goal 1; leg 2 takes
    3 steps of 0.5 m."""
    far = (9.0, 9.0, 0.0)      # poses of inactive steps must not matter
    pose = [[(1, 0, 0), (2, 0, 0), (2, 0.5, 0), (2, 1.5, 0), far, far],
            [(0.5, 0, 0), (2, 0, 0), (2, 0.5, 0), (2, 1.0, 0), (2, 1.5, 0), far]]
    driven = [[(1, 0, 0), (2, 0, 0), (2, 1.0, 0), (2, 1.5, 0), far, far],
              [(0.5, 0, 0), (0.5, 0, 0), (2, 0.5, 0), (2, 1.0, 0), (2, 1.5, 0), far]]
    leg = [[0, 0, 1, 1, 2, 2], [0, 0, 1, 1, 1, 2]]
    active = [[1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 0]]
    reached = [[0, 1, 0, 1, 0, 0], [0, 0, 0, 0, 1, 0]]
    timeout = [[0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0]]
    collision = [[0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 0, 0]]
    t = lambda a, dtype: np.swapaxes(np.asarray(a, dtype), 0, 1)     # (R, T) -> (T, R)
    return {"pose": t(pose, np.float32), "driven": t(driven, np.float32), "leg": t(leg, np.int32),
            "active": t(active, bool), "reached": t(reached, bool), "timeout": t(timeout, bool),
            "collision": t(collision, bool), "start_pose": np.zeros((2, 3), np.float32),
            "goals": np.array([[2.0, 0.0], [2.0, 1.5]], np.float32)}


def test_summarise_legs_on_a_scripted_trajectory():
    s = ln.summarise_legs(scripted_records(), DT)
    g1, g2 = s["legs"]
    assert g1["goal"] == 1 and g1["goal_xy"] == [2.0, 0.0] and g1["repetitions"] == 2
    assert (g1["reached"], g1["success"], g1["clean"]) == (1, 0.5, 0.5)
    assert g1["distance_m"] == {"mean": 2.0, "std": 0.0}       # rep 0 only: 1 + 1 m
    assert g1["time_s"] == {"mean": 1.0, "std": 0.0}           # 2 steps x 0.5 s
    assert (g1["collisions"], g1["timeouts"]) == (0, 1)
    assert g1["engagements"] == {"mean": 0.5, "total": 1}
    assert (g2["reached"], g2["success"], g2["clean"]) == (2, 1.0, 0.5)
    # rep 0: 1 m into the wall + 1 m after the put-back (the 0.5 m carried back not counted);
    # rep 1: 3 x 0.5 m, starting where it was carried to (its 1.5 m carry not counted either)
    assert g2["distance_m"] == pytest.approx({"mean": 1.75, "std": 0.25})
    assert g2["time_s"] == pytest.approx({"mean": 1.25, "std": 0.25})
    assert (g2["collisions"], g2["timeouts"]) == (1, 0)
    assert g2["engagements"] == {"mean": 0.5, "total": 1}
    loop = s["loop"]
    assert (loop["reached"], loop["success"], loop["clean"]) == (1, 0.5, 0.0)
    assert loop["distance_m"] == {"mean": 4.0, "std": 0.0}
    assert loop["time_s"] == {"mean": 2.0, "std": 0.0}
    assert loop["engagements"] == {"mean": 1.0, "total": 2}


def test_loop_table_rows():
    scripted = ln.summarise_legs(scripted_records(), DT)
    never = scripted_records()
    never["reached"][:] = False
    table = ln.loop_table({"scripted": scripted, "never": ln.summarise_legs(never, DT)})
    lines = table.splitlines()
    assert lines[0].startswith("| Goal | Method | Success")
    assert "| 1 | scripted | 0.50 (1/2) | 2.00 ± 0.00 | 1.0 ± 0.0 | 0.50 (1) |" in lines
    assert "| 2 | scripted | 1.00 (2/2) | 1.75 ± 0.25 | 1.2 ± 0.2 | 0.50 (1) |" in lines
    assert "| loop | scripted | 0.50 (1/2) | 4.00 ± 0.00 | 2.0 ± 0.0 | 1.00 (2) |" in lines
    assert "| 1 | never | 0.00 (0/2) | n/a | n/a | 0.50 (1) |" in lines
    assert len(lines) == 2 + 3 * 2


def test_loop_figure_writes_a_png(tmp_path):
    out = tmp_path / "loop.png"
    other = scripted_records()
    other["driven"][..., 1] += 0.3
    ln.loop_figure("office", {"scripted": scripted_records(), "shifted": other}, out, height_px=200)
    with Image.open(out) as img:
        img.verify()
    with Image.open(out) as img:
        assert img.format == "PNG" and img.height > 200
    assert (os.stat(out).st_mode & 0o777) == umask_mode()
    assert os.listdir(tmp_path) == ["loop.png"]          # no temp file left behind
    with pytest.raises(GTRLError, match="does not exist"):
        ln.loop_figure("office", {"a": other}, tmp_path / "missing" / "x.png")


def test_nearest_path_pose_prefers_the_latest_of_equally_near_poses():
    # leg 0 turns in place at the origin (yaw 0 -> 1) then drives on; its last row is padding
    poses = jnp.asarray([[[0, 0, 0], [0, 0, 1.0], [1, 0, 0.5], [0.1, 0, 2.0]],
                         [[5, 5, 0], [5, 5, 0], [5, 5, 0], [5, 5, 0]]], jnp.float32)
    valid = jnp.asarray([[True, True, True, False], [True] * 4])
    paths = ln.LegPaths(poses=poses, valid=valid, arrival=poses[:, 2])
    np.testing.assert_allclose(ln.nearest_path_pose(paths, 0, jnp.array([0.1, 0.0])), [0, 0, 1.0])
    np.testing.assert_allclose(ln.nearest_path_pose(paths, 0, jnp.array([0.8, 0.3])), [1, 0, 0.5])
    np.testing.assert_allclose(ln.nearest_path_pose(paths, 1, jnp.array([0.0, 0.0])), [5, 5, 0])


@pytest.mark.parametrize("world", sorted(ln.LOOP_ROUTES))
def test_routes_are_valid_episodes(world):
    env = make_env(world, **SMALL)
    route = ln.LOOP_ROUTES[world]
    ln.check_route(env, route)
    assert len(route.goals) == 4
    # a loop: the last goal brings the robot back to its start
    assert np.hypot(*np.subtract(route.goals[-1], route.start[:2])) <= env.config.goal_radius
    starts = np.asarray(jax.jit(lambda k: ln.jittered_starts(env, route, k), **fast_compile_options(True))(
        jax.random.split(jax.random.PRNGKey(3), 64)))
    dev = starts - np.asarray(route.start)
    assert np.all(np.abs(dev[:, :2]) <= ln.JITTER_XY + 1e-6)
    assert np.all(np.abs(dev[:, 2]) <= ln.JITTER_YAW + 1e-6)
    assert np.all(clearance(env, starts) >= env.config.start_clearance)
    assert len(np.unique(starts.round(4), axis=0)) == 64


def test_check_route_and_leg_time_errors():
    env = make_env("office", **SMALL)
    start = ln.LOOP_ROUTES["office"].start
    with pytest.raises(GTRLError, match="inside an obstacle"):
        ln.check_route(env, ln.LoopRoute(start, ((-2.7, 2.0),)))      # inside a room block
    with pytest.raises(GTRLError, match="at least one goal"):
        ln.check_route(env, ln.LoopRoute(start, ()))
    with pytest.raises(GTRLError, match="leg_time_s"):
        ln.leg_step_count(0.1, env.dt)
    assert ln.leg_step_count(60.0, 0.2) == 300
    assert ln.leg_step_count(1.1, 0.2) == 5          # 6 steps would take 1.2 s


# ---------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def office():
    """(env, expert, route, paths) of the office (FAST physics)."""
    env = make_env("office", **FAST)
    expert = Expert(env)
    route = ln.LOOP_ROUTES["office"]
    return env, expert, route, ln.expert_paths(env, route, expert, jit_options=fast_compile_options(True))


POLICIES = ("expert", "expert", "straight", "still", "homing")


def homing(obs):
    """An observation-only policy: turn towards the goal state's bearing, drive when facing it
    (straight through walls, so it needs put-backs)."""
    bearing = obs["goal"][:, 1]
    return jnp.stack([jnp.where(jnp.abs(bearing) < 0.1, 1.0, -1.0),
                      jnp.clip(4.0 * bearing, -1.0, 1.0)], axis=-1)


@pytest.fixture(scope="module")
def mixed(office):
    """Records of one run_loop with put-backs whose repetitions use POLICIES in order:
    'straight' drives on at full speed (into walls), 'still' never moves (every leg fails),
    'homing' sees only the observation (`obs_policy`)."""
    env, expert, route, paths = office
    expert_act, homing_act = ln.expert_policy(expert, route), ln.obs_policy(homing)

    def policy(state):
        return (expert_act(state).at[2].set(jnp.array([1.0, 0.0])).at[3].set(jnp.array([-1.0, 0.0]))
                .at[4].set(homing_act(state)[4]))

    run = jax.jit(lambda k: ln.run_loop(env, policy, route, k, put_back=paths),
                  **fast_compile_options(True))
    keys = jax.random.split(jax.random.PRNGKey(11), len(POLICIES))
    return jax.tree_util.tree_map(np.asarray, run(keys))


def reps(records, which):
    """The records of some repetitions only."""
    idx = [i for i, name in enumerate(POLICIES) if name == which]
    return {k: (v if k == "goals" else v[idx] if k == "start_pose" else v[:, idx])
            for k, v in records.items()}


@pytest.mark.slow
def test_expert_paths_are_clear_and_end_at_the_goals(office):
    env, _, route, paths = office
    poses, valid = np.asarray(paths.poses), np.asarray(paths.valid)
    np.testing.assert_allclose(poses[0, 0], route.start, atol=1e-6)
    for k, goal in enumerate(route.goals):
        assert np.linalg.norm(np.asarray(paths.arrival[k, :2]) - goal) <= env.config.goal_radius
        leg = poses[k][valid[k]]
        np.testing.assert_allclose(leg[-1], paths.arrival[k])
        if k:
            np.testing.assert_allclose(leg[0], paths.arrival[k - 1])   # legs join up
        assert np.all(clearance(env, leg) >= env.config.collision_margin)


@pytest.mark.slow
@pytest.mark.parametrize("world", sorted(ln.LOOP_ROUTES))
def test_the_expert_drives_every_route(world):
    """From the exact start and three jittered ones: every goal in time, no collision (else
    expert_paths raises), with the default physics."""
    env = make_env(world, **SMALL)
    paths = ln.expert_paths(env, ln.LOOP_ROUTES[world], keys=jax.random.split(jax.random.PRNGKey(7), 3),
                            jit_options=fast_compile_options(True))
    assert paths.poses.shape[0] == 4


@pytest.mark.slow
def test_expert_loop_reaches_every_goal_without_engagements(office, mixed):
    env = office[0]
    s = ln.summarise_legs(reps(mixed, "expert"), env.dt)
    for row in s["legs"]:
        assert row["success"] == 1.0 and row["engagements"]["total"] == 0
        assert 0 < row["time_s"]["mean"] < 60.0 and row["distance_m"]["mean"] > 3.0
    assert s["loop"]["clean"] == 1.0
    rec = reps(mixed, "expert")
    # each leg ends within goal_radius of its goal, and the next leg starts right there
    for r in range(2):
        ends = np.flatnonzero(rec["reached"][:, r])
        assert len(ends) == 4
        d = np.linalg.norm(rec["pose"][ends, r, :2] - rec["goals"], axis=-1)
        assert np.all(d <= env.config.goal_radius)
        assert np.all(rec["leg"][ends + 1, r][:-1] == [1, 2, 3])
    assert not rec["active"][ends[-1] + 1:].any()


@pytest.mark.slow
def test_collisions_put_the_robot_back_on_the_expert_path(office, mixed):
    env, _, _, paths = office
    rec = reps(mixed, "straight")
    hits = np.flatnonzero(rec["collision"][:, 0] & ~rec["timeout"][:, 0])
    assert len(hits) > 0
    poses, valid = np.asarray(paths.poses), np.asarray(paths.valid)
    for t in hits:
        leg, back, hit = rec["leg"][t, 0], rec["pose"][t, 0], rec["driven"][t, 0]
        path = poses[leg][valid[leg]]
        d = np.linalg.norm(path[:, :2] - hit[:2], axis=-1)
        on = np.flatnonzero(np.all(np.abs(path - back) < 1e-5, axis=1))
        assert len(on) and d[on].max() <= d.min() + 1e-3        # a nearest pose of that path
        assert float(clearance(env, back)) >= env.config.collision_margin
        assert rec["leg"][t + 1, 0] == leg                       # the leg goes on
    s = ln.summarise_legs(rec, env.dt)
    assert s["loop"]["engagements"]["total"] == len(hits) + sum(r["timeouts"] for r in s["legs"])


@pytest.mark.slow
def test_failed_legs_carry_the_robot_to_the_goal(office, mixed):
    env, _, route, paths = office
    rec = reps(mixed, "still")
    steps = ln.leg_step_count(60.0, env.dt)
    ends = np.flatnonzero(rec["timeout"][:, 0])
    np.testing.assert_array_equal(ends, steps * np.arange(1, 5) - 1)    # each leg: 60 s
    np.testing.assert_allclose(rec["pose"][ends, 0], paths.arrival, atol=1e-6)
    s = ln.summarise_legs(rec, env.dt)
    assert all(r["success"] == 0.0 and r["engagements"]["total"] == 1 for r in s["legs"])
    assert math.isnan(s["legs"][0]["time_s"]["mean"]) and s["loop"]["success"] == 0.0


@pytest.mark.slow
def test_one_loop_step_switches_the_goal_or_puts_the_robot_back(office):
    """rep 0 reaches goal 1 (0.6 m ahead): leg 2 starts there, the goal state follows goal 2 at
    once and the frame stack continues; rep 1 hits the north wall: it is put back on the path,
    its leg and clock go on and its frame stack restarts."""
    env, _, route, paths = office
    goals = jnp.asarray(route.goals, jnp.float32)
    poses = jnp.asarray([[goals[0, 0] - 0.6, goals[0, 1], 0.0], [-5.3, 4.5, math.pi / 2]])
    def one(key, pose, clock, action):
        state = _with_leg(env.reset_to(key, pose, goals[0]))
        return (state, *ln._loop_step(env, goals, 300, env.config.goal_radius, paths, state,
                                       clock, action))

    step = jax.jit(jax.vmap(one), **fast_compile_options(True))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    before, nxt, clock, rec = step(keys, poses, jnp.array([5, 5]), jnp.array([[1.0, 0.0]] * 2))
    np.testing.assert_array_equal(rec["reached"], [True, False])
    np.testing.assert_array_equal(rec["collision"], [False, True])
    np.testing.assert_array_equal(nxt.info["leg"], [1, 0])
    np.testing.assert_array_equal(clock, [0, 6])
    np.testing.assert_allclose(nxt.info["goal_xy"], goals[jnp.array([1, 0])])
    np.testing.assert_allclose(nxt.obs["goal"][0], goal_state(nxt.info["pose"][0], goals[1],
                                                               env.config.lambda_goal), atol=1e-6)
    c = env.config.channels
    np.testing.assert_array_equal(nxt.obs["image"][0, ..., :-c], before.obs["image"][0, ..., c:])
    newest = nxt.obs["image"][1, ..., -c:]
    np.testing.assert_array_equal(nxt.obs["image"][1], jnp.tile(newest, (1, 1, env.config.frames)))
    path = np.asarray(paths.poses[0])[np.asarray(paths.valid[0])]
    assert np.any(np.all(np.abs(path - np.asarray(nxt.info["pose"][1])) < 1e-5, axis=1))


def _with_leg(state, leg=0):
    """A NavEnv state as run_loop keeps it: with the loop's leg index."""
    return state.replace(info={**state.info, "leg": jnp.int32(leg)})


@pytest.mark.slow
def test_an_observation_policy_sees_each_new_goal(office, mixed):
    """Homing on the goal state reaches goals 2-4 only if the observation follows the switch."""
    s = ln.summarise_legs(reps(mixed, "homing"), office[0].dt)
    assert [r["reached"] for r in s["legs"]] == [1, 1, 1, 1]
    assert s["loop"]["engagements"]["total"] > 0 and s["loop"]["clean"] == 0.0


@pytest.mark.slow
def test_loop_figure_of_the_runs(mixed, tmp_path):
    by_method = {name: reps(mixed, name) for name in dict.fromkeys(POLICIES)}
    ln.loop_figure("office", by_method, tmp_path / "office_loop.png")
    with Image.open(tmp_path / "office_loop.png") as img:
        assert img.format == "PNG" and img.width > 600
