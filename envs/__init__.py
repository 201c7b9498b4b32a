"""The vectorisable MJX navigation world: worlds as data, fisheye raycast cameras, NavEnv.

    from envs import make_env
    env = make_env("lab")                 # or "office", "procedural[:SEED]", a JSON path, a World
    state = env.reset(jax.random.key(0))
    state = env.step(state, jnp.zeros(2))

Importing this package is cheap; jax/mujoco load on first use of the names below.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "World": "envs.world", "Box": "envs.world", "Cylinder": "envs.world",
    "load_world": "envs.world_catalog", "world_arrays": "envs.world",
    "BUILTIN_WORLDS": "envs.world_catalog",
    "EnvConfig": "envs.env_config", "RandomizationConfig": "envs.env_config",
    "default_config": "envs.env_config",
    "NavEnv": "envs.nav_env", "State": "envs.nav_env", "make_env": "envs.nav_env",
    "AutoReset": "envs.wrappers", "VmapWrapper": "envs.wrappers",
    "FisheyeCamera": "envs.camera", "Renderer": "envs.raycast", "render_frame": "envs.raycast",
    "goal_state": "envs.reward", "reward": "envs.reward", "wrap_angle": "envs.reward",
    "footprint_clearance": "envs.collision", "point_clearance": "envs.collision",
    "OccupancyGrid": "envs.occupancy", "occupancy_grid": "envs.occupancy",
    "generate_world": "envs.procedural",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'envs' has no attribute {name!r}")
    module = importlib.import_module(_EXPORTS[name])
    return getattr(module, "generate" if name == "generate_world" else name)
