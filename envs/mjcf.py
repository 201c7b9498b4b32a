"""World -> MJCF -> mujoco.MjModel -> mjx.Model, with a planar robot on velocity actuators.

The robot body sits on three joints (slide x, slide y, hinge yaw, in that order, all in the
world frame) driven by one velocity actuator each; `command` -> world-frame joint velocity
targets (v cos(yaw), v sin(yaw), omega), refreshed every physics substep. The gains are
deadbeat: with the semi-implicit Euler integrator a velocity servo of gain kv = inertia /
timestep moves qvel exactly onto its target in one substep (qvel' = qvel + h kv (u - qvel) / M
= u; M is diagonal because the body's centre of mass lies on the yaw axis), and the position
then advances by h * u, so the commanded velocity is the motion from the first substep on.
The options keep mjx.step lean for batching: Euler without implicit damping (no Cholesky
custom call), the sparse mass-matrix path, no gravity, no contacts.

Nothing collides physically: every geom has contype = conaffinity = 0 (contacts are also
disabled), and the env checks the footprint's clearance geometrically after each substep.
Geom order = the casters' geom ids: floor (0), boxes, cylinders, then the robot's chassis.
All geoms share one material because `mjx.ray` ignores geoms of a model without one.
"""
from __future__ import annotations

import math

import jax
import mujoco

from envs.mjx_import import mjx
from envs.world import World

ROBOT_MASS = 20.0          # kg, about an AgileX Scout Mini
CHASSIS_HEIGHT = 0.25      # m, only drawn (no physical role)


def _f(x: float) -> str:
    return f"{x:.10g}"


def world_to_mjcf(world: World, timestep: float, footprint: tuple[float, float]) -> str:
    """MJCF text of `world` plus the robot, for a physics `timestep` in seconds."""
    length, width = footprint
    izz = ROBOT_MASS * (length ** 2 + width ** 2) / 12.0
    kv_slide = ROBOT_MASS / timestep  # deadbeat: the target velocity is reached in one substep
    kv_yaw = izz / timestep
    obstacle = 'contype="0" conaffinity="0" material="matte"'
    geoms = [f'<geom name="floor" type="plane" size="0 0 1" rgba="{" ".join(map(_f, world.floor_rgba[0]))}" {obstacle}/>']
    for i, b in enumerate(world.boxes):
        geoms.append(
            f'<geom name="box{i}" type="box" pos="{_f(b.center[0])} {_f(b.center[1])} {_f(b.height / 2)}" '
            f'size="{_f(b.half_size[0])} {_f(b.half_size[1])} {_f(b.height / 2)}" '
            f'euler="0 0 {_f(math.degrees(b.yaw))}" rgba="{" ".join(map(_f, b.rgba))}" {obstacle}/>')
    for i, c in enumerate(world.cylinders):
        geoms.append(
            f'<geom name="cyl{i}" type="cylinder" pos="{_f(c.center[0])} {_f(c.center[1])} {_f(c.height / 2)}" '
            f'size="{_f(c.radius)} {_f(c.height / 2)}" rgba="{" ".join(map(_f, c.rgba))}" {obstacle}/>')
    body = "\n      ".join([
        '<inertial pos="0 0 0" mass="{m}" diaginertia="{i} {i} {izz}"/>'.format(
            m=_f(ROBOT_MASS), i=_f(izz), izz=_f(izz)),
        '<joint name="slide_x" type="slide" axis="1 0 0"/>',
        '<joint name="slide_y" type="slide" axis="0 1 0"/>',
        '<joint name="hinge_yaw" type="hinge" axis="0 0 1"/>',
        f'<geom name="chassis" type="box" pos="0 0 {_f(CHASSIS_HEIGHT / 2)}" '
        f'size="{_f(length / 2)} {_f(width / 2)} {_f(CHASSIS_HEIGHT / 2)}" rgba="0.9 0.6 0.1 1" {obstacle}/>',
    ])
    return f"""<mujoco model="gtrl_{world.name}">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="{_f(timestep)}" integrator="Euler" jacobian="sparse" gravity="0 0 0">
    <flag contact="disable" eulerdamp="disable"/>
  </option>
  <asset>
    <material name="matte" rgba="1 1 1 1"/>
  </asset>
  <worldbody>
    {chr(10).join("    " + g for g in geoms).strip()}
    <body name="robot" pos="0 0 0">
      {body}
    </body>
  </worldbody>
  <actuator>
    <velocity name="v_x" joint="slide_x" kv="{_f(kv_slide)}"/>
    <velocity name="v_y" joint="slide_y" kv="{_f(kv_slide)}"/>
    <velocity name="v_yaw" joint="hinge_yaw" kv="{_f(kv_yaw)}"/>
  </actuator>
</mujoco>
"""


def build_model(world: World, timestep: float, footprint: tuple[float, float]):
    """(mujoco.MjModel, mjx.Model, robot body id) for `world`."""
    mj_model = mujoco.MjModel.from_xml_string(world_to_mjcf(world, timestep, footprint))
    robot_body = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "robot")
    # This process's own device: mjx's default, jax.devices()[0], belongs to process 0 in a
    # multi-process run, and other processes cannot compile programs that close over it.
    return mj_model, mjx.put_model(mj_model, device=jax.local_devices()[0]), robot_body
