"""Worlds as data: built-in files, validation errors, procedural generator, occupancy grid."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from envs.collision import footprint_circumradius, rect_rect_clearance, rect_point_sdf
from envs.occupancy import largest_free_component, occupancy_grid
from envs.procedural import generate
from envs.world import World, world_arrays, world_from_dict
from envs.world_catalog import load_world
from gtrl_common.errors import GTRLError


def test_builtin_worlds_load_and_match_the_reference_layout():
    lab = load_world("lab")
    assert 20 <= len(lab.boxes) + len(lab.cylinders) <= 40
    walls = {b.name: b for b in lab.boxes if b.name.startswith("wall_")}
    # inner wall faces at x = +-7.5, y = +-8 (REFERENCE.md)
    assert walls["wall_east"].center[0] - walls["wall_east"].half_size[0] == pytest.approx(7.5)
    assert walls["wall_west"].center[0] + walls["wall_west"].half_size[0] == pytest.approx(-7.5)
    assert walls["wall_north"].center[1] - walls["wall_north"].half_size[1] == pytest.approx(8.0)
    assert walls["wall_south"].center[1] + walls["wall_south"].half_size[1] == pytest.approx(-8.0)
    office = load_world("office")
    assert office.name == "office" and len(office.boxes) > 4
    assert any(b.yaw != 0 for b in lab.boxes) and lab.cylinders


def test_every_shipped_world_loads_and_has_free_space():
    from envs.world_catalog import BUILTIN_WORLDS
    assert {"lab", "office"} <= set(BUILTIN_WORLDS)
    for name in BUILTIN_WORLDS:
        world = load_world(name)
        grid = occupancy_grid(world, 0.1, inflate=footprint_circumradius(0.6, 0.4) + 0.05)
        assert largest_free_component(grid).sum() * 0.01 > 4.0, name  # > 4 m^2 drivable


def test_world_json_roundtrip(tmp_path):
    lab = load_world("lab")
    path = tmp_path / "copy.json"
    path.write_text(json.dumps(lab.to_json()))
    assert load_world(str(path)) == lab
    assert load_world(lab) is lab


def _base():
    return {"bounds": {"xmin": -2, "xmax": 2, "ymin": -2, "ymax": 2},
            "boxes": [{"center": [0, 0], "half_size": [0.5, 0.5], "height": 1.0}]}


@pytest.mark.parametrize("mutate, message", [
    (lambda w: w.pop("bounds"), "missing key"),
    (lambda w: w["boxes"][0].pop("height"), "missing key"),
    (lambda w: w["boxes"][0].update(half_size=[0.5, -1]), "half_size must be two positive"),
    (lambda w: w["boxes"][0].update(height=float("nan")), "must be finite"),
    (lambda w: w["boxes"][0].update(center=[1.8, 0]), "outside the bounds"),
    (lambda w: w["boxes"][0].update(rgba=[1, 0, 0, 2]), "rgba values must lie in"),
    (lambda w: w["boxes"][0].update(colour=[1, 0, 0, 1]), "unknown key"),
    (lambda w: w.update(cylinders=[{"center": [0, 1.9], "radius": 0.3, "height": 1}]), "outside the bounds"),
    (lambda w: w.update(cylinders=[{"center": [0, 1], "radius": 0, "height": 1}]), "radius must be > 0"),
    (lambda w: w["bounds"].update(xmin=3), "xmin < xmax"),
    (lambda w: w["boxes"][0].update(yaw="north"), "must be a number"),
    (lambda w: w.update(boxes=[]), "at least one box or cylinder"),
])
def test_bad_world_dicts_raise_clear_errors(mutate, message):
    world = _base()
    mutate(world)
    with pytest.raises(GTRLError, match=message):
        world_from_dict(world, "test.json")


def test_bad_world_files_and_names(tmp_path):
    bad = tmp_path / "broken.json"
    bad.write_text('{"bounds": ')
    with pytest.raises(GTRLError, match="not valid JSON"):
        load_world(str(bad))
    with pytest.raises(GTRLError, match="neither a built-in world"):
        load_world("no_such_world")
    with pytest.raises(GTRLError, match="seed after 'procedural:'"):
        load_world("procedural:abc")
    with pytest.raises(GTRLError, match="must be a JSON object"):
        bad.write_text("[1, 2]")
        load_world(str(bad))


def test_procedural_is_seeded_spaced_and_connected():
    a, b, c = generate(seed=3), generate(seed=3), generate(seed=4)
    assert a == b and a != c
    assert load_world("procedural:3") == a
    obstacles = [o for o in a.boxes if not o.name.startswith("wall_")] + list(a.cylinders)
    assert len(obstacles) >= 8
    rects = [o for o in obstacles if hasattr(o, "half_size")]
    for i, p in enumerate(rects):  # every pair of boxes at least min_gap apart
        for q in rects[i + 1:]:
            d = rect_rect_clearance((*p.center, math.cos(p.yaw), math.sin(p.yaw), *p.half_size),
                                    (*q.center, math.cos(q.yaw), math.sin(q.yaw), *q.half_size), xp=np)
            assert d >= 1.0 - 1e-9
    # one connected free region for a robot that turns in place (min_gap > turning diameter)
    grid = occupancy_grid(a, 0.1, inflate=footprint_circumradius(0.6, 0.4) + 0.05)
    assert largest_free_component(grid).sum() == (~grid.occupied).sum()


def test_occupancy_grid_marks_obstacles_and_inflation():
    world = World("one", (-2, -2, 2, 2), boxes=(world_from_dict(_base()).boxes[0],))
    grid = occupancy_grid(world, 0.1)
    centers = grid.centers()
    inside_box = (np.abs(centers[..., 0]) < 0.5) & (np.abs(centers[..., 1]) < 0.5)
    assert grid.occupied[inside_box].all()
    assert not grid.occupied[np.hypot(centers[..., 0], centers[..., 1]) > 1.0].any()
    fat = occupancy_grid(world, 0.1, inflate=0.4)
    assert fat.occupied.sum() > grid.occupied.sum()
    row, col = fat.cell_of([0.05, 0.05])
    assert fat.occupied[row, col]
    with pytest.raises(GTRLError):
        occupancy_grid(world, -1.0)


def test_world_arrays_layout():
    lab = load_world("lab")
    arr = world_arrays(lab)
    nb, nc = len(lab.boxes), len(lab.cylinders)
    assert arr.box_center.shape == (nb, 2) and arr.cyl_radius.shape == (nc,)
    assert arr.geom_rgb.shape == (1 + nb + nc, 3)
    np.testing.assert_allclose(arr.geom_rgb[1], lab.boxes[0].rgba[:3])


def test_rect_point_sdf_is_exact():
    # unit square at the origin rotated by 90 deg is the same square
    d = rect_point_sdf(np.array([2.0, 0.0, 0.2]), np.array([0.0, 3.0, 0.1]), 0.0, 0.0,
                       math.cos(math.pi / 2), math.sin(math.pi / 2), 1.0, 1.0, xp=np)
    np.testing.assert_allclose(d, [1.0, 2.0, -0.8], atol=1e-12)


def test_footprint_clearance_matches_brute_force():
    """Exact rectangle clearance vs the minimum point clearance over a dense footprint outline."""
    from env_fixtures import mixed_world
    from envs.collision import footprint_clearance, point_clearance
    world = mixed_world()
    arrays = world_arrays(world)
    rng = np.random.default_rng(0)
    length, width, step = 0.6, 0.4, 0.002
    u = np.concatenate([np.arange(-0.3, 0.3, step), np.full(int(0.4 / step), 0.3),
                        np.arange(0.3, -0.3, -step), np.full(int(0.4 / step), -0.3)])
    v = np.concatenate([np.full(int(0.6 / step), -0.2), np.arange(-0.2, 0.2, step),
                        np.full(int(0.6 / step), 0.2), np.arange(0.2, -0.2, -step)])
    poses = np.column_stack([rng.uniform(-4.9, 4.9, 300), rng.uniform(-4.9, 4.9, 300),
                             rng.uniform(-math.pi, math.pi, 300)])
    exact = footprint_clearance(arrays, poses, length, width, xp=np)
    overlapping = 0
    for pose, d in zip(poses, exact):
        c, s = math.cos(pose[2]), math.sin(pose[2])
        px, py = pose[0] + c * u - s * v, pose[1] + s * u + c * v
        brute = point_clearance(arrays, px, py, xp=np).min()
        if brute > 0.003:  # clearly separated: the exact distance equals the outline's
            assert d == pytest.approx(brute, abs=0.0015)
        elif brute < -0.003:  # an outline point inside an obstacle: overlap
            assert d < 0
            overlapping += 1
    assert overlapping > 20  # the sample covered both cases
