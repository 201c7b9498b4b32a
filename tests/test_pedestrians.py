"""Pedestrians (envs/pedestrians.py): none by default; deterministic from the key; they never
enter an obstacle or each other and never stride faster than they walk; the caster sees one
exactly where a static cylinder would be; the robot touching one is a collision that stops it
clear; the expert's look-ahead brakes or turns for one on its path."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import make_env, pedestrians
from envs.collision import point_clearance
from envs.wrappers import AutoReset
from gtrl_common.errors import GTRLError

SMALL = dict(image_width=16, image_height=12)


def test_none_by_default_and_bad_settings():
    env = make_env("lab", **SMALL)
    assert env.place_pedestrians(jax.random.key(0), jnp.zeros(3)) is None   # reset keeps no "peds"
    for field, value, message in [("pedestrians", -1, "integer >= 0"),
                                  ("pedestrian_speed", (1.0, 0.5), "low <= high"),
                                  ("pedestrian_height", 0.4, "above the camera"),
                                  ("pedestrian_speed", (0.5, 2.9), "thin wall")]:
        with pytest.raises(GTRLError, match=message):
            make_env("lab", **SMALL, **{field: value})


@pytest.fixture(scope="module")
def crowd():
    """16 pedestrians in the lab, 8 envs x 150 auto-reset steps of a random robot."""
    env = make_env("lab", **SMALL, pedestrians=16, max_steps=50)
    auto, n = AutoReset(env), 8

    @jax.jit
    def run(key):
        state = jax.vmap(env.reset)(jax.random.split(key, n))

        def body(st, k):
            a = jnp.clip(jax.random.uniform(k, (n, 2), minval=-1.0, maxval=1.0).at[:, 0].add(0.6), -1, 1)
            new = jax.vmap(auto.step)(st, a)
            return new, (st.info["peds"], new.info["peds"], new.done, new.info["collision"])
        return jax.lax.scan(body, state, jax.random.split(key, 150))[1]

    return env, run


@pytest.mark.slow                        # the crowd program (~27 s, shared with the next test)
def test_deterministic_from_the_key(crowd):
    env, run = crowd
    a, b, c = run(jax.random.key(1)), run(jax.random.key(1)), run(jax.random.key(2))
    np.testing.assert_array_equal(np.asarray(a[1]["xy"]), np.asarray(b[1]["xy"]))
    assert not np.array_equal(np.asarray(a[1]["xy"]), np.asarray(c[1]["xy"]))


@pytest.mark.slow
def test_never_inside_an_obstacle_or_each_other_and_no_faster_than_they_walk(crowd):
    env, run = crowd
    before, after, done, _ = (jax.tree_util.tree_map(np.asarray, x) for x in run(jax.random.key(3)))
    cfg = env.config
    xy = after["xy"].reshape(-1, 2)
    clear = point_clearance(env.arrays, xy[:, 0], xy[:, 1], xp=np)
    assert clear.min() >= cfg.pedestrian_radius + 0.02 - 1e-4
    gap = np.linalg.norm(after["xy"][..., :, None, :] - after["xy"][..., None, :, :], axis=-1)
    gap += np.eye(cfg.pedestrians) * 1e9
    assert gap.min() >= 2 * cfg.pedestrian_radius + 0.1 - 1e-4
    stride = np.linalg.norm(after["xy"] - before["xy"], axis=-1)[done == 0]   # same episode
    assert stride.max() <= cfg.pedestrian_speed[1] * cfg.dt + 1e-5
    assert (stride > 0.05).mean() > 0.5                                    # and they do walk
    speed = after["speed"]
    assert speed.min() >= cfg.pedestrian_speed[0] and speed.max() <= cfg.pedestrian_speed[1]


def test_the_caster_sees_a_pedestrian_where_a_static_cylinder_would_be():
    from envs.camera import FisheyeCamera
    from envs.raycast import Renderer
    from envs.world import Cylinder, world_arrays
    from envs.world_catalog import load_world
    import dataclasses

    lab = load_world("lab")
    spot = (-3.5, -2.3)
    with_cyl = dataclasses.replace(lab, cylinders=(*lab.cylinders, Cylinder(
        center=spot, radius=0.25, height=1.7, rgba=(0.5, 0.5, 0.5, 1.0))))
    cam = FisheyeCamera(64, 48)
    static = Renderer(cam, world_arrays(with_cyl), noise_std=0.0)
    moving = Renderer(cam, world_arrays(lab), noise_std=0.0, moving=1)
    pose = jnp.array([-5.0, -2.3, 0.0])
    t0, g0, _, _ = jax.jit(static.cast)(pose)
    t1, g1, _, _ = jax.jit(lambda p, xy: moving.cast(p, None, None, xy))(pose, jnp.array([spot]))
    np.testing.assert_array_equal(np.asarray(g0), np.asarray(g1))
    np.testing.assert_allclose(np.asarray(t0), np.asarray(t1), rtol=1e-6, atol=1e-6)
    assert (np.asarray(g1) == static.scene.num_geoms - 1).mean() > 0.02   # it is in view


def _pedestrian_ahead(env, distance, speed=0.0):
    """The robot at (-5, -2.3) facing +x, one pedestrian `distance` m ahead, standing still."""
    state = jax.jit(env.reset_to)(jax.random.key(0), jnp.array([-5.0, -2.3, 0.0]),
                                  jnp.array([3.0, -2.3]))
    far = jnp.full((env.config.pedestrians, 2), 0.0).at[:, 0].set(5.0) + jnp.arange(
        env.config.pedestrians)[:, None] * jnp.array([0.0, 1.0])
    xy = far.at[0].set(jnp.array([-5.0 + distance, -2.3]))
    peds = {"xy": xy, "target": xy, "speed": jnp.full((env.config.pedestrians,), speed)}
    return state.replace(info={**state.info, "peds": peds})


@pytest.mark.slow                        # an env and an expert program with pedestrians (~30 s)
def test_touching_a_pedestrian_is_a_collision_that_stops_the_robot_clear_and_the_expert_brakes():
    env = make_env("lab", **SMALL, pedestrians=2, max_steps=50)
    state = _pedestrian_ahead(env, 1.6)
    step = jax.jit(env.step)
    hit = None
    for i in range(8):
        state = step(state, jnp.array([1.0, 0.0]))          # full speed at it
        clear = float(env.clearance(state.info["pose"], state.info["peds"]))
        assert clear >= env.config.collision_margin - 1e-5
        if float(state.info["collision"]):
            hit = i
            break
    assert hit is not None and hit >= 1                      # ~1 m to cover at 1 m/s, dt 0.2 s
    # the expert, driving to a goal behind the pedestrian: blind to it, it drives into it;
    # with its look-ahead it does not
    from envs.expert import Expert
    expert = Expert(env)
    act = jax.jit(expert.action)
    collided = {}
    for sees in (False, True):
        state = _pedestrian_ahead(env, 1.2)
        field = jax.jit(expert.field)(state.info["goal_xy"])
        collided[sees] = False
        for _ in range(12):
            peds = state.info["peds"] if sees else None
            state = step(state, act(field, state.info["pose"], state.info["goal_xy"], peds))
            collided[sees] |= bool(float(state.info["collision"]))
            if float(state.done):
                break
    assert collided == {False: True, True: False}


@pytest.mark.slow                        # a reset program with pedestrians (~13 s)
def test_placement_keeps_out_of_the_robots_way():
    env = make_env("lab", **SMALL, pedestrians=8)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(7), 32))
    xy, pose = np.asarray(states.info["peds"]["xy"]), np.asarray(states.info["pose"])
    d = np.linalg.norm(xy - pose[:, None, :2], axis=-1)
    assert (d >= env.config.pedestrian_keepout - 1e-5).mean() > 0.99
    assert math.isfinite(float(np.asarray(states.metrics["clearance"]).min()))
    assert np.asarray(states.metrics["clearance"]).min() > env.config.collision_margin


def test_shading_rows_follow_the_table_layout():
    env = make_env("lab", **SMALL, pedestrians=3)
    rows = np.asarray(pedestrians.shading_rows(jnp.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]),
                                               env.config))
    assert rows.shape == (3, env.renderer.tables.geoms.shape[1])
    np.testing.assert_array_equal(rows[:, 1:3], [[1, 2], [3, 4], [5, 6]])
    assert (rows[:, 7] == 1.7).all() and (rows[:, 8] == 0.25).all()
