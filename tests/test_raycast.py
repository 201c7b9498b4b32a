"""Both raycasters against MuJoCo's own `mj_ray` (C implementation) on random rays."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from env_fixtures import boxes_only, mixed_world
from envs.camera import FisheyeCamera
from envs.collision import point_clearance
from envs.mjcf import build_model
from envs.raycast import HitCode, Renderer, analytic_scene, cast_analytic, cast_mjx
from envs.shading import pixel_noise, shade, shading_tables
from envs.world import world_arrays

N_ORIGINS, N_RAYS = 6, 400


def _random_origins(world, rng, n):
    """Camera positions in free space (clearance > 0.1 m) of the world."""
    arrays = world_arrays(world)
    xmin, ymin, xmax, ymax = world.bounds
    out = []
    while len(out) < n:
        x, y = rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)
        if point_clearance(arrays, np.array(x), np.array(y), xp=np) > 0.1:
            out.append((x, y))
    return out


def _mj_ray_reference(mj_model, robot_body, origin, dirs):
    data = mujoco.MjData(mj_model)
    data.qpos[:] = [100.0, 100.0, 0.0]  # robot far away (and excluded anyway)
    mujoco.mj_forward(mj_model, data)
    gid = np.zeros(1, np.int32)
    normal = np.zeros(3)
    dist, ids, normals = [], [], []
    for v in dirs.astype(np.float64):
        d = mujoco.mj_ray(mj_model, data, np.asarray(origin, np.float64), v, None, 1, robot_body, gid, normal)
        dist.append(np.inf if d < 0 else d)
        ids.append(int(gid[0]) if d >= 0 else -1)
        normals.append(normal.copy())
    return np.array(dist), np.array(ids), np.array(normals)


@pytest.fixture(scope="module")
def mixed():
    world = mixed_world()
    mj_model, mjx_model, robot_body = build_model(world, 0.05, (0.6, 0.4))
    return world, mj_model, mjx_model, robot_body


@pytest.mark.parametrize("oz", [0.5, 1.3, 0.28])
def test_analytic_caster_matches_mj_ray(mixed, oz):
    scene = analytic_scene(world_arrays(mixed[0]), oz)
    _compare_with_mj_ray(mixed, oz, lambda ox, oy, c, s, dirs: cast_analytic(scene, ox, oy, c, s, dirs))


@pytest.mark.parametrize("oz", [0.28, pytest.param(0.5, marks=pytest.mark.slow),
                                pytest.param(1.3, marks=pytest.mark.slow)])
def test_analytic_caster_at_a_randomised_camera_height_matches_mj_ray(mixed, oz):
    """Domain randomisation casts with a traced camera height within the scene's jitter:
    primitives whose top it may be above or below take the general slab ("mid" groups)."""
    scene = analytic_scene(world_arrays(mixed[0]), 0.8, jitter=0.6)
    assert any("mid" in g for g in (scene.aligned, scene.rotated, scene.cylinders))
    _compare_with_mj_ray(mixed, oz, lambda ox, oy, c, s, dirs: cast_analytic(
        scene, ox, oy, c, s, dirs, jnp.float32(oz)))


def _compare_with_mj_ray(mixed, oz, cast_fn):
    world, mj_model, _, robot_body = mixed
    rng = np.random.default_rng(int(oz * 10))
    cast = jax.jit(cast_fn)
    hits = set()
    for ox, oy in _random_origins(world, rng, N_ORIGINS):
        dirs_world = rng.normal(size=(N_RAYS, 3))
        dirs_world /= np.linalg.norm(dirs_world, axis=1, keepdims=True)
        yaw = rng.uniform(-math.pi, math.pi)  # rays are given in a yawed robot frame
        c, s = math.cos(yaw), math.sin(yaw)
        robot = np.stack([c * dirs_world[:, 0] + s * dirs_world[:, 1],
                          -s * dirs_world[:, 0] + c * dirs_world[:, 1], dirs_world[:, 2]], axis=1)
        t, gid = cast(ox, oy, c, s, tuple(robot.T.astype(np.float32)))
        t, gid = np.asarray(t), np.asarray(gid)
        ref_t, ref_id, _ = _mj_ray_reference(mj_model, robot_body, (ox, oy, oz), dirs_world)
        np.testing.assert_array_equal(np.isfinite(t), np.isfinite(ref_t))
        finite = np.isfinite(ref_t)
        np.testing.assert_allclose(t[finite], ref_t[finite], atol=1e-4, rtol=1e-5)
        np.testing.assert_array_equal(gid, ref_id)
        hits |= set(gid[finite].tolist())
    assert len(hits) >= 8  # the rays saw floor, walls, boxes of every kind and cylinders


def test_mjx_caster_matches_mj_ray_on_boxes(mixed):
    world = boxes_only(mixed[0])
    mj_model, mjx_model, robot_body = build_model(world, 0.05, (0.6, 0.4))
    mj_data = mujoco.MjData(mj_model)
    mj_data.qpos[:] = [100.0, 100.0, 0.0]
    mujoco.mj_forward(mj_model, mj_data)
    from envs.mjx_import import mjx
    data = mjx.put_data(mj_model, mj_data)
    rng = np.random.default_rng(7)
    cast = jax.jit(lambda o, d: cast_mjx(mjx_model, data, robot_body, o, d))
    for ox, oy in _random_origins(world, rng, 3):
        dirs = rng.normal(size=(200, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        t, gid = cast(jnp.array([ox, oy, 0.5]), jnp.asarray(dirs, jnp.float32))
        ref_t, ref_id, _ = _mj_ray_reference(mj_model, robot_body, (ox, oy, 0.5), dirs)
        finite = np.isfinite(ref_t)
        np.testing.assert_array_equal(np.isfinite(np.asarray(t)), finite)
        np.testing.assert_allclose(np.asarray(t)[finite], ref_t[finite], atol=1e-4, rtol=1e-5)
        np.testing.assert_array_equal(np.asarray(gid), ref_id)


def test_shading_normals_match_mj_ray(mixed):
    """The normal shading derives from the hit point equals MuJoCo's surface normal."""
    world, mj_model, _, robot_body = mixed
    arrays = world_arrays(world)
    tables = shading_tables(arrays)
    rng = np.random.default_rng(3)
    (ox, oy), = _random_origins(world, rng, 1)
    dirs = rng.normal(size=(300, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ref_t, ref_id, ref_n = _mj_ray_reference(mj_model, robot_body, (ox, oy, 0.5), dirs)
    ok = np.isfinite(ref_t)
    light = np.array([0.5, 0.3, 0.8]) / np.linalg.norm([0.5, 0.3, 0.8])
    expected_lambert = 0.55 + 0.45 * ref_n[ok] @ light
    # shade() on a white world: the colour = lambert * falloff (floor tiles excluded)
    white = tables.geoms.copy()
    white[:, 9:12] = 1.0
    from envs.shading import ShadingTables
    rgb = shade(ShadingTables(white, np.ones((2, 3), np.float32), tables.floor_tile),
                jnp.array([ox, oy, 0.5]), tuple(jnp.asarray(dirs.T, jnp.float32)),
                jnp.asarray(np.where(ok, ref_t, np.inf), jnp.float32), jnp.asarray(ref_id, jnp.int32))
    lambert = np.asarray(rgb[0])[ok] * (1 + 0.06 * ref_t[ok])
    np.testing.assert_allclose(lambert, expected_lambert, atol=2e-3)


def test_hit_code_roundtrip():
    code = HitCode(40)
    t = jnp.array([0.0, 0.123456, 7.5, 999.0, jnp.inf, 2000.0])
    key = code.encode(t, jnp.array([0, 3, 39, 5, 7, 8]))
    dt, gid = code.decode(key)
    np.testing.assert_allclose(np.asarray(dt)[:4], np.asarray(t)[:4], atol=1 / code.scale + 1e-6)
    assert np.asarray(gid).tolist() == [0, 3, 39, 5, -1, -1]
    assert np.isinf(np.asarray(dt)[4:]).all()
    # keys order like distances
    assert (np.diff(np.asarray(code.encode(jnp.array([0.1, 0.2, 5.0, 50.0]), 9))) > 0).all()


def test_pixel_noise_is_gaussian_and_keyed():
    n = pixel_noise(jax.random.key(1), 20000, 3, 0.05)
    n = np.asarray(n)
    assert n.shape == (20000, 3) and n.dtype == np.float32
    assert abs(n.mean()) < 0.002 and n.std() == pytest.approx(0.05, rel=0.03)
    assert abs(np.corrcoef(n[:, 0], n[:, 1])[0, 1]) < 0.03  # channels independent
    assert abs(np.mean(np.abs(n) > 0.1) - 0.0455) < 0.006   # two-sigma tail of a Gaussian
    assert not np.array_equal(n, np.asarray(pixel_noise(jax.random.key(2), 20000, 3, 0.05)))
    np.testing.assert_array_equal(n, np.asarray(pixel_noise(jax.random.key(1), 20000, 3, 0.05)))


def test_renderer_output_dtype_and_no_nans(mixed):
    world = mixed[0]
    cam = FisheyeCamera(32, 24)
    r = Renderer(cam, world_arrays(world), channels=1, noise_std=0.05)
    img = jax.jit(r.render)(jnp.array([0.0, 0.0, 0.3]), jax.random.key(0))
    assert img.shape == (24, 32, 1) and img.dtype == jnp.uint8

    def shaded(pose):                   # jitted: run eagerly, every op would compile on its own
        t, gid, dirs, origin = r.cast(pose)
        return shade(r.tables, origin, dirs, t, gid)

    rgb = jax.jit(shaded)(jnp.array([0.0, 0.0, 0.3]))
    assert np.isfinite(np.asarray(rgb)).all()
