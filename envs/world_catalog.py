"""Where worlds come from: the built-in files in envs/worlds/, seeded procedural rooms, your own
JSON files, or World objects. `load_world(spec)` turns any of them into a validated World.

It sits above both envs.world (the data and its checks) and envs.procedural (the generator),
so that neither imports the other.
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from envs import procedural
from envs.world import World, validate_world, world_from_dict
from gtrl_common.errors import GTRLError

WORLDS_DIR = Path(__file__).parent / "worlds"
# every file shipped in envs/worlds/ is a built-in world: lab, office, ...
BUILTIN_WORLDS = tuple(sorted(p.stem for p in WORLDS_DIR.glob("*.json")))


def load_world(spec: "str | os.PathLike | World") -> World:
    """A World from a built-in name ('lab', 'office', any file in envs/worlds/), 'procedural[:SEED]',
    a JSON path or a World."""
    if isinstance(spec, World):
        return validate_world(spec, f"world {spec.name!r}")
    if not isinstance(spec, (str, os.PathLike)):
        raise GTRLError(f"world must be a name, a path or a World, got {type(spec).__name__}")
    text = os.fspath(spec)
    if text in BUILTIN_WORLDS:
        path = WORLDS_DIR / f"{text}.json"
    elif text == "procedural" or text.startswith("procedural:"):
        seed_text = text.partition(":")[2] or "0"
        try:
            seed = int(seed_text)
        except ValueError:
            raise GTRLError(f"world {text!r}: the seed after 'procedural:' must be an integer") from None
        return procedural.generate(seed=seed)
    else:
        path = Path(text)
        if not path.is_file():
            raise GTRLError(f"world {text!r} is neither a built-in world {list(BUILTIN_WORLDS)}, "
                            f"'procedural[:SEED]', nor an existing JSON file")
    try:
        obj = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise GTRLError(f"{path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except OSError as e:
        raise GTRLError(f"{path}: cannot read the world file ({e.strerror})") from None
    world = world_from_dict(obj, str(path))
    # messages name a built-in world by its name, a user's world by its file
    return dataclasses.replace(world, source="") if text in BUILTIN_WORLDS else world
