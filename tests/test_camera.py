"""Fisheye camera geometry: ray model, projection, and where objects land in rendered frames."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.camera import FisheyeCamera
from envs.raycast import Renderer
from envs.world import Box, World, world_arrays
from gtrl_common.errors import GTRLError

W, H = 128, 96
RED = (1.0, 0.0, 0.0, 1.0)
GREY = (0.5, 0.5, 0.5, 1.0)


def test_rays_are_unit_equidistant_and_masked():
    cam = FisheyeCamera(160, 120)
    dirs, mask = cam.rays()
    assert dirs.shape == (160 * 120, 3) and dirs.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0, atol=1e-6)
    theta, _ = cam.pixel_angles()
    # equidistant: angle from the axis grows linearly with the pixel radius, 110 deg at W/2
    assert cam.focal * math.radians(110) == pytest.approx(80.0)
    np.testing.assert_allclose(np.arccos(np.clip(dirs[:, 0], -1, 1)), theta.ravel(), atol=1e-3)
    assert mask.reshape(120, 160)[0, 0] == 0 and mask.reshape(120, 160)[60, 80] == 1
    assert mask.mean() == pytest.approx(0.896, abs=0.01)  # circle of radius 80 px cut by 120 rows
    # left half of the image looks to the robot's left (+y), top rows look up (+z)
    img = dirs.reshape(120, 160, 3)
    assert (img[60, :80, 1] > 0).all() and (img[60, 80:, 1] < 0).all()
    assert (img[:60, 80, 2] > 0).all() and (img[60:, 80, 2] < 0).all()


def test_project_inverts_rays():
    cam = FisheyeCamera(64, 48, 220.0)
    dirs, mask = cam.rays()
    col, row = cam.project(dirs)
    jj, ii = np.meshgrid(np.arange(64), np.arange(48))
    np.testing.assert_allclose(col[mask], jj.ravel()[mask], atol=1e-3)
    np.testing.assert_allclose(row[mask], ii.ravel()[mask], atol=1e-3)


def test_bad_camera_values():
    with pytest.raises(GTRLError):
        FisheyeCamera(1, 10)
    with pytest.raises(GTRLError):
        FisheyeCamera(16, 12, fov_deg=400)


def _world_with_red_box(x, y):
    walls = (Box((0, 9.9), (10, 0.1), 2.0, 0, GREY), Box((0, -9.9), (10, 0.1), 2.0, 0, GREY),
             Box((9.9, 0), (0.1, 9.8), 2.0, 0, GREY), Box((-9.9, 0), (0.1, 9.8), 2.0, 0, GREY))
    red = Box((x, y), (0.15, 0.15), 1.5, 0.0, RED, "target")
    return World("probe", (-10, -10, 10, 10), walls + (red,))


@pytest.fixture(scope="module")
def render_at():
    cam = FisheyeCamera(W, H, 220.0, mount_forward=0.21, mount_height=0.5)

    def render(box_xy, yaw=0.0):
        r = Renderer(cam, world_arrays(_world_with_red_box(*box_xy)), noise_std=0.0)
        # robot placed so that the camera sits at the origin
        pose = jnp.array([-0.21 * math.cos(yaw), -0.21 * math.sin(yaw), yaw])
        return np.asarray(jax.jit(r.render)(pose, jax.random.key(0))), cam
    return render


def _is_red(px):
    """Pure red after shading: red well above zero, green and blue (almost) nothing."""
    return (px[..., 0] > 30) & (px[..., 1] * 4 < px[..., 0]) & (px[..., 2] * 4 < px[..., 0])


def _red_columns(img):
    """Mean column of pure-red pixels in the two rows around the horizon."""
    rows = img[H // 2 - 1:H // 2 + 1].astype(int)
    red = _is_red(rows)
    assert red.any(), "the red box is not visible"
    return np.nonzero(red)[1].mean()


@pytest.mark.parametrize("box_xy, yaw, direction", [
    ((3.0, 0.0), 0.0, (1, 0, 0)),          # straight ahead -> centre columns
    ((0.0, 3.0), 0.0, (0, 1, 0)),          # 90 deg left
    ((0.0, -3.0), 0.0, (0, -1, 0)),        # 90 deg right
    ((0.0, 3.0), math.pi / 2, (1, 0, 0)),  # robot turned left: the box is ahead again
    ((-2.0, 2.0), 0.0, (-1, 1, 0)),        # 135 deg left: outside the 220 deg lens
])
def test_objects_land_where_the_equidistant_model_predicts(render_at, box_xy, yaw, direction):
    img, cam = render_at(box_xy, yaw)
    col, _ = cam.project(np.asarray(direction, float))
    theta = math.atan2(math.hypot(direction[1], direction[2]), direction[0])
    if theta > math.radians(110):
        rows = img[H // 2 - 1:H // 2 + 1].astype(int)
        assert not _is_red(rows).any()
        return
    assert _red_columns(img) == pytest.approx(float(col), abs=0.75)
    if direction == (1, 0, 0):
        assert abs(_red_columns(img) - (W - 1) / 2) < 1.0
    if direction == (0, 1, 0):  # 90 deg left: u = -f pi/2 from the centre
        assert _red_columns(img) == pytest.approx(W / 2 - cam.focal * math.pi / 2 - 0.5, abs=0.75)


def test_sky_floor_and_black_corners(render_at):
    img, _ = render_at((3.0, 0.0))
    assert (img[0, 0] == 0).all() and (img[-1, -1] == 0).all()          # outside the lens
    top, bottom = img[1, W // 2].astype(int), img[-2, W // 2].astype(int)
    assert top[2] > top[0] + 30                                          # sky is blue
    assert abs(bottom[0] - bottom[2]) < 40 and bottom.sum() > 100        # floor tile, grey
