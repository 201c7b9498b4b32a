"""A navigation world as plain data: bounds, boxes and vertical cylinders standing on a floor.

Units are metres and radians, colours are rgba in [0, 1]. Every object stands on the floor
(z = 0) and rises to its `height`. Walls are boxes. `bounds` is the rectangle that contains
the whole world: every object must lie inside it, and leaving it counts as a collision.

A world file is JSON:

    {"name": "lab",
     "bounds": {"xmin": -7.7, "xmax": 7.7, "ymin": -8.2, "ymax": 8.2},
     "boxes": [{"name": "wall_north", "center": [0, 8.1], "half_size": [7.7, 0.1],
                "height": 2.0, "yaw": 0.0, "rgba": [0.85, 0.82, 0.75, 1]}],
     "cylinders": [{"name": "bin", "center": [1, 2], "radius": 0.2, "height": 0.6,
                    "rgba": [0.8, 0.3, 0.2, 1]}],
     "floor_rgba": [[0.55, 0.53, 0.5, 1], [0.42, 0.4, 0.38, 1]], "floor_tile": 0.5}

`name`, `yaw`, `rgba`, `cylinders`, `floor_rgba`, `floor_tile` and `description` are optional.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from gtrl_common.errors import GTRLError

DEFAULT_RGBA = (0.6, 0.6, 0.6, 1.0)
DEFAULT_FLOOR_RGBA = ((0.55, 0.53, 0.50, 1.0), (0.42, 0.40, 0.38, 1.0))
_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class Box:
    """A box on the floor: centre (x, y), half sizes along its own x/y axes, height, yaw."""
    center: tuple[float, float]
    half_size: tuple[float, float]
    height: float
    yaw: float = 0.0
    rgba: tuple[float, float, float, float] = DEFAULT_RGBA
    name: str = ""

    def corners(self) -> np.ndarray:
        """The four (x, y) corners of the box's floor rectangle, shape (4, 2)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hx, hy = self.half_size
        local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.asarray(self.center)


@dataclasses.dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder on the floor: centre (x, y), radius, height."""
    center: tuple[float, float]
    radius: float
    height: float
    rgba: tuple[float, float, float, float] = DEFAULT_RGBA
    name: str = ""


@dataclasses.dataclass(frozen=True)
class World:
    """Bounds (xmin, ymin, xmax, ymax), obstacles and floor look of one world."""
    name: str
    bounds: tuple[float, float, float, float]
    boxes: tuple[Box, ...]
    cylinders: tuple[Cylinder, ...] = ()
    floor_rgba: tuple[tuple[float, ...], tuple[float, ...]] = DEFAULT_FLOOR_RGBA
    floor_tile: float = 0.5
    description: str = ""
    source: str = dataclasses.field(default="", compare=False)
    """The file it was read from ("" if built in code), for messages: not part of what the
    world is (equal worlds from two files share their compiled programs and caches)."""

    @property
    def label(self) -> str:
        """How messages name the world: its file where it came from one, else its name."""
        return f"world file {self.source}" if self.source else f"world {self.name!r}"

    @property
    def num_geoms(self) -> int:
        """Obstacles plus the floor (the floor is geom 0 for the casters and MuJoCo)."""
        return 1 + len(self.boxes) + len(self.cylinders)

    def to_json(self) -> dict:
        """The JSON-ready dict that `world_from_dict` (and `load_world`) reads back to an equal World."""
        return {
            "name": self.name, "description": self.description,
            "bounds": dict(zip(("xmin", "ymin", "xmax", "ymax"), self.bounds)),
            "boxes": [{"name": b.name, "center": list(b.center), "half_size": list(b.half_size),
                       "height": b.height, "yaw": b.yaw, "rgba": list(b.rgba)} for b in self.boxes],
            "cylinders": [{"name": c.name, "center": list(c.center), "radius": c.radius,
                           "height": c.height, "rgba": list(c.rgba)} for c in self.cylinders],
            "floor_rgba": [list(c) for c in self.floor_rgba], "floor_tile": self.floor_tile,
        }


# ----------------------------------------------------------------------------- validation

def _number(value: Any, where: str, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise GTRLError(f"{where}: {what} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise GTRLError(f"{where}: {what} must be finite, got {value!r}")
    return float(value)


def _positive(value: Any, where: str, what: str) -> float:
    x = _number(value, where, what)
    if x <= 0:
        raise GTRLError(f"{where}: {what} must be > 0, got {value!r}")
    return x


def _vector(value: Any, n: int, where: str, what: str) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise GTRLError(f"{where}: {what} must be a list of {n} numbers, got {value!r}")
    return tuple(_number(v, where, what) for v in value)


def _rgba(value: Any, where: str) -> tuple[float, float, float, float]:
    rgba = _vector(value, 4, where, "rgba")
    if not all(0.0 <= c <= 1.0 for c in rgba):
        raise GTRLError(f"{where}: rgba values must lie in [0, 1], got {list(value)}")
    return rgba  # type: ignore[return-value]


def _keys(obj: Any, where: str, required: set[str], optional: set[str]) -> dict:
    if not isinstance(obj, dict):
        raise GTRLError(f"{where}: must be a JSON object, got {type(obj).__name__}")
    missing = sorted(required - obj.keys())
    if missing:
        raise GTRLError(f"{where}: missing key(s) {missing}")
    unknown = sorted(obj.keys() - required - optional)
    if unknown:
        raise GTRLError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(required | optional)}")
    return obj


def _name(obj: dict, where: str) -> str:
    name = obj.get("name", "")
    if not isinstance(name, str):
        raise GTRLError(f"{where}: name must be a string, got {name!r}")
    return name


def _parse_box(obj: Any, where: str) -> Box:
    _keys(obj, where, {"center", "half_size", "height"}, {"name", "yaw", "rgba"})
    where = f"{where} ({obj['name']!r})" if obj.get("name") else where
    half = _vector(obj["half_size"], 2, where, "half_size")
    if min(half) <= 0:
        raise GTRLError(f"{where}: half_size must be two positive numbers, got {list(half)}")
    return Box(center=_vector(obj["center"], 2, where, "center"), half_size=half,  # type: ignore[arg-type]
               height=_positive(obj["height"], where, "height"),
               yaw=_number(obj.get("yaw", 0.0), where, "yaw"),
               rgba=_rgba(obj.get("rgba", list(DEFAULT_RGBA)), where), name=_name(obj, where))


def _parse_cylinder(obj: Any, where: str) -> Cylinder:
    _keys(obj, where, {"center", "radius", "height"}, {"name", "rgba"})
    where = f"{where} ({obj['name']!r})" if obj.get("name") else where
    return Cylinder(center=_vector(obj["center"], 2, where, "center"),  # type: ignore[arg-type]
                    radius=_positive(obj["radius"], where, "radius"),
                    height=_positive(obj["height"], where, "height"),
                    rgba=_rgba(obj.get("rgba", list(DEFAULT_RGBA)), where), name=_name(obj, where))


def _parse_bounds(value: Any, where: str) -> tuple[float, float, float, float]:
    where = f"{where}: bounds"
    obj = _keys(value, where, {"xmin", "xmax", "ymin", "ymax"}, set())
    xmin, xmax, ymin, ymax = (_number(obj[k], where, k) for k in ("xmin", "xmax", "ymin", "ymax"))
    if not (xmin < xmax and ymin < ymax):
        raise GTRLError(f"{where}: need xmin < xmax and ymin < ymax, got {obj}")
    return (xmin, ymin, xmax, ymax)


def world_from_dict(obj: Any, source: str = "world") -> World:
    """Parse and validate a world dict (the JSON format in this module's docstring)."""
    _keys(obj, source, {"bounds", "boxes"},
          {"name", "description", "cylinders", "floor_rgba", "floor_tile"})
    bounds = _parse_bounds(obj["bounds"], source)
    for key in ("boxes", "cylinders"):
        if not isinstance(obj.get(key, []), list):
            raise GTRLError(f"{source}: {key} must be a list, got {type(obj[key]).__name__}")
    boxes = tuple(_parse_box(b, f"{source}: boxes[{i}]") for i, b in enumerate(obj["boxes"]))
    cylinders = tuple(_parse_cylinder(c, f"{source}: cylinders[{i}]")
                      for i, c in enumerate(obj.get("cylinders", [])))
    floor = obj.get("floor_rgba", [list(c) for c in DEFAULT_FLOOR_RGBA])
    if not isinstance(floor, list) or len(floor) != 2:
        raise GTRLError(f"{source}: floor_rgba must be a list of two rgba colours, got {floor!r}")
    floor_rgba = tuple(_rgba(c, f"{source}: floor_rgba[{i}]") for i, c in enumerate(floor))
    name = obj.get("name", Path(source).stem)
    description = obj.get("description", "")
    if not isinstance(name, str) or not isinstance(description, str):
        raise GTRLError(f"{source}: name and description must be strings")
    world = World(name=name, bounds=bounds, boxes=boxes, cylinders=cylinders,
                  floor_rgba=floor_rgba,  # type: ignore[arg-type]
                  floor_tile=_positive(obj.get("floor_tile", 0.5), source, "floor_tile"),
                  description=description, source=str(source) if source != "world" else "")
    return validate_world(world, source)


def validate_world(world: World, source: str = "world") -> World:
    """Check a World built in code the same way a file is checked; returns it unchanged."""
    if not isinstance(world, World):
        raise GTRLError(f"{source}: expected a World, got {type(world).__name__}")
    _check_fields(world, source)
    xmin, ymin, xmax, ymax = world.bounds
    if not world.boxes and not world.cylinders:
        raise GTRLError(f"{source}: a world needs at least one box or cylinder")
    for i, box in enumerate(world.boxes):
        pts = box.corners()
        if (pts[:, 0].min() < xmin - _EPS or pts[:, 0].max() > xmax + _EPS
                or pts[:, 1].min() < ymin - _EPS or pts[:, 1].max() > ymax + _EPS):
            raise GTRLError(f"{source}: boxes[{i}] ({box.name!r}) reaches outside the bounds "
                            f"{world.bounds}: corners {np.round(pts, 3).tolist()}; move it or "
                            f"enlarge the bounds")
    for i, cyl in enumerate(world.cylinders):
        (x, y), r = cyl.center, cyl.radius
        if x - r < xmin - _EPS or x + r > xmax + _EPS or y - r < ymin - _EPS or y + r > ymax + _EPS:
            raise GTRLError(f"{source}: cylinders[{i}] ({cyl.name!r}) at {cyl.center} with radius "
                            f"{r} reaches outside the bounds {world.bounds}")
    return world


def _check_fields(world: World, source: str) -> None:
    """Run the per-field file checks (sizes, finiteness, colours) on a World object."""
    obj = world.to_json()
    if not isinstance(world.name, str) or not isinstance(world.description, str):
        raise GTRLError(f"{source}: name and description must be strings")
    _parse_bounds(obj["bounds"], source)
    for i, b in enumerate(obj["boxes"]):
        _parse_box(b, f"{source}: boxes[{i}]")
    for i, c in enumerate(obj["cylinders"]):
        _parse_cylinder(c, f"{source}: cylinders[{i}]")
    for i, c in enumerate(obj["floor_rgba"]):
        _rgba(c, f"{source}: floor_rgba[{i}]")
    _positive(world.floor_tile, source, "floor_tile")


# ----------------------------------------------------------------------------- arrays

class WorldArrays(NamedTuple):
    """A World as float64 numpy arrays (host side; jnp turns them into float32 constants).

    Geom ids, shared by the casters, shading and MuJoCo: 0 = floor, 1..nb = boxes in file
    order, nb+1..nb+nc = cylinders in file order, -1 = no hit.
    """
    bounds: np.ndarray        # (4,) xmin, ymin, xmax, ymax
    box_center: np.ndarray    # (nb, 2)
    box_half: np.ndarray      # (nb, 2) half sizes along the box's own axes
    box_height: np.ndarray    # (nb,)
    box_yaw: np.ndarray       # (nb,)
    cyl_center: np.ndarray    # (nc, 2)
    cyl_radius: np.ndarray    # (nc,)
    cyl_height: np.ndarray    # (nc,)
    geom_rgb: np.ndarray      # (1 + nb + nc, 3); row 0 = the floor's first tile colour
    floor_rgb: np.ndarray     # (2, 3) the two checker colours
    floor_tile: float


def world_arrays(world: World) -> WorldArrays:
    """Pack a World's primitives into arrays for the collision checks, casters and shading."""
    f = lambda rows, width: np.asarray(rows, dtype=np.float64).reshape(-1, width)
    return WorldArrays(
        bounds=np.asarray(world.bounds, dtype=np.float64),
        box_center=f([b.center for b in world.boxes], 2),
        box_half=f([b.half_size for b in world.boxes], 2),
        box_height=f([b.height for b in world.boxes], 1)[:, 0],
        box_yaw=f([b.yaw for b in world.boxes], 1)[:, 0],
        cyl_center=f([c.center for c in world.cylinders], 2),
        cyl_radius=f([c.radius for c in world.cylinders], 1)[:, 0],
        cyl_height=f([c.height for c in world.cylinders], 1)[:, 0],
        geom_rgb=f([world.floor_rgba[0][:3]] + [b.rgba[:3] for b in world.boxes]
                   + [c.rgba[:3] for c in world.cylinders], 3),
        floor_rgb=f([c[:3] for c in world.floor_rgba], 3),
        floor_tile=float(world.floor_tile),
    )
