"""The policy file: one `.npz` of float32 arrays plus a `__meta__` JSON entry (numpy + stdlib).

Every reader and writer of exported policies goes through this module: the robot runtime
(`gtrl_jax.runtime.inference`), `gtrl export`, `gtrl train --init`, imitation pre-training and the
MultiModal-CIL baseline. A file holds

- one float32 array per parameter under its '/'-joined Flax name
  ('encoder/block_0/qkv/kernel', 'actor/mean/bias', 'cil/conv_0/kernel', ...);
- `__meta__`: UTF-8 JSON bytes (a uint8 array) with `format` ("gtrl-policy" for an actor,
  "gtrl-cil" for the CIL baseline) and `format_version`, the full model config under `model`
  (image geometry included), the image size, channels and frame stack, the goal normaliser λ,
  the action mapping (v_max, ω_max) and the source.

`read` checks the container and the metadata; `validate` checks every actor parameter's shape
against what the metadata's model needs (`expected_shapes`) and that every weight is finite, so
a bad file fails at load with one `PolicyFileError` (a ValueError) naming what is wrong, never
at the first `act`. `write` is atomic (temp file + rename) with the umask's file mode.
"""
from __future__ import annotations

import json
import math
import os
import types
import zipfile

import numpy as np

from gtrl_jax import encoders  # the encoder registry: numpy + standard library only

FORMAT = "gtrl-policy"
CIL_FORMAT = "gtrl-cil"
FORMAT_VERSION = 1
META_KEY = "__meta__"
# Model-config fields that are tuples (JSON stores lists).
_TUPLE_FIELDS = ("grid", "conv_channels", "actor_hidden", "critic_hidden")
# The camera geometry, owned by the env, written into `model` too (format version 1 had it
# there) and at the top level of the metadata.
IMAGE_FIELDS = ("image_height", "image_width", "channels", "frames")
ACTION_MAPPING = "v = (a0 + 1) / 2 * v_max; omega = a1 * omega_max"
# The control period's range (low exclusive): a camera policy deciding every 1 ms or less, or
# less often than every 10 s, is a damaged file (a period of 0 ran a robot loop at ~3 kHz).
CONTROL_PERIOD_RANGE = (1e-3, 10.0)


class PolicyFileError(ValueError):
    """A policy file that cannot be used: missing, truncated, of another format, or with
    weights that do not fit its metadata. The message says which."""


# --- reading ----------------------------------------------------------------------------

def read(path, formats: tuple[str, ...] = (FORMAT,)) -> tuple[dict, dict]:
    """(meta, {name: array}) of a policy file whose format is one of `formats`."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise PolicyFileError(f"{path!r} is a folder, not a policy file (.npz)")
    if not os.path.isfile(path):
        raise PolicyFileError(f"policy file {path!r} does not exist; write one with `gtrl export`")
    if os.path.getsize(path) == 0:
        raise PolicyFileError(f"policy file {path!r} is empty (0 bytes): an interrupted copy? "
                              f"export it again")
    if not zipfile.is_zipfile(path):     # numpy would try it as a pickle and say allow_pickle
        raise PolicyFileError(f"{path!r} is not a gtrl policy file: one is a .npz (zip) "
                              f"archive written by `gtrl export`, and this file is not one "
                              f"(another kind of file, or damaged)")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise PolicyFileError(f"{path!r} is not a gtrl policy file (.npz): "
                              f"{type(e).__name__}: {e}") from None
    if META_KEY not in arrays:
        raise PolicyFileError(f"{path!r} has no {META_KEY!r} entry: not a file written by "
                              f"`gtrl export`")
    try:
        meta = json.loads(arrays.pop(META_KEY).tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PolicyFileError(f"{path!r}: unreadable {META_KEY!r} metadata ({e})") from None
    if not isinstance(meta, dict):
        raise PolicyFileError(f"{path!r}: {META_KEY!r} is not a JSON object")
    if meta.get("format") not in formats:
        raise PolicyFileError(f"{path!r} is not a {' or '.join(formats)} file "
                              f"(format={meta.get('format')!r})")
    version = meta.get("format_version", FORMAT_VERSION if meta["format"] == CIL_FORMAT else None)
    if version != FORMAT_VERSION:
        raise PolicyFileError(f"{path!r} has format version {version!r}; this version of gtrl "
                              f"reads version {FORMAT_VERSION}: export it again with this version")
    if not isinstance(meta.get("model"), dict):
        raise PolicyFileError(f"{path!r}: the metadata has no 'model' entry (the network "
                              f"config); the file is damaged or was not written by gtrl")
    return meta, arrays


def model_fields(meta: dict) -> dict:
    """The metadata's model config (ModelConfig's fields: the camera geometry left out) with
    JSON lists turned back into tuples."""
    return {k: tuple(v) if k in _TUPLE_FIELDS and isinstance(v, list) else v
            for k, v in meta["model"].items() if k not in IMAGE_FIELDS}


def model_config(meta: dict) -> types.SimpleNamespace:
    """The metadata's model config as attributes (cfg.dim, cfg.grid, ...), what the encoders'
    functions read in place of a ModelConfig (the runtime has none)."""
    return types.SimpleNamespace(**model_fields(meta))


def image_shape(meta: dict) -> tuple[int, int, int]:
    """(H, W, C·K) of the image stacks the policy reads."""
    return (int(meta["image_height"]), int(meta["image_width"]),
            int(meta["channels"]) * int(meta["frames"]))


def policy_meta(model: dict, camera, fmt: str = FORMAT, source: str = "") -> dict:
    """The metadata of a new file: `model` the ModelConfig fields; `camera` anything with the
    env's image_height, image_width, channels, frames, v_max, omega_max, lambda_goal, dt and
    goal_radius (an EnvConfig) — what the runtime must match."""
    geometry = {k: int(getattr(camera, k)) for k in IMAGE_FIELDS}
    return {"format": fmt, "format_version": FORMAT_VERSION, "model": {**model, **geometry},
            **geometry, "ln_eps": model.get("ln_eps"),
            "gelu": "erf" if model.get("gelu_exact", True) else "tanh",
            "goal_lambda": float(camera.lambda_goal), "v_max": float(camera.v_max),
            "omega_max": float(camera.omega_max),
            "action_mapping": ACTION_MAPPING,
            # what a robot runtime must match: decide every dt (the frame stack spans
            # (frames - 1) * dt), and the goal radius ξ the policy was trained to stop within
            "control_period_s": float(camera.dt), "frame_spacing_s": float(camera.dt),
            "goal_radius": float(camera.goal_radius),
            "source": str(source)}


# --- what the metadata must hold ---------------------------------------------------------

class _MetaCheck:
    """Type and range checks of metadata fields, each failure one PolicyFileError naming the
    field, the value and what it must be."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, name: str, value, want: str):
        raise PolicyFileError(f"{self.source}: metadata field {name!r} = {value!r} must be "
                              f"{want}; the file is damaged or was not written by `gtrl export`: "
                              f"export it again")

    def integer(self, name: str, value, low: int = 1) -> int:
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= low):
            self.fail(name, value, f"an integer >= {low}")
        return value

    def number(self, name: str, value, low: float = 0.0, high: float = math.inf) -> float:
        """A finite number with low < value <= high."""
        if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                and math.isfinite(value) and low < value <= high):
            want = f"a finite number > {low:g}" + (f" and <= {high:g}" if high < math.inf else "")
            self.fail(name, value, want)
        return float(value)

    def choice(self, name: str, value, options: tuple):
        if not (isinstance(value, type(options[0])) and value in options):
            self.fail(name, value, f"one of {options}")
        return value

    def int_list(self, name: str, value, length: int | None = None) -> list:
        if not (isinstance(value, (list, tuple)) and len(value) >= 1
                and (length is None or len(value) == length)
                and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value)):
            self.fail(name, value, f"a list of {length or 'one or more'} positive integers")
        return value


def check_meta(meta: dict, source: str = "policy file") -> None:
    """PolicyFileError unless every metadata field an actor's runtime reads has the right type
    and range: the camera geometry (and the model's copy of it), the action mapping, the goal
    normaliser, the control period, the goal radius and the model config of its encoder."""
    c = _MetaCheck(source)
    model = meta.get("model")
    if not isinstance(model, dict):
        c.fail("model", model, "the network config (a JSON object)")
    for name in IMAGE_FIELDS:
        if name not in meta:
            c.fail(name, None, "present (the camera geometry the policy reads)")
        c.integer(name, meta[name])
    c.choice("channels", meta["channels"], (1, 3))
    for name in IMAGE_FIELDS:   # format version 1 keeps a copy in the model config
        if name in model and model[name] != meta[name]:
            c.fail(f"model.{name}", model[name], f"equal to {name} = {meta[name]!r}")
    c.number("goal_lambda", meta.get("goal_lambda"))
    c.number("v_max", meta.get("v_max"))
    c.number("omega_max", meta.get("omega_max"))
    if "action_mapping" in meta:   # the runtime implements this one mapping only
        c.choice("action_mapping", meta["action_mapping"], (ACTION_MAPPING,))
    for name in ("control_period_s", "frame_spacing_s"):   # absent in older exports
        if name in meta:
            c.number(name, meta[name], *CONTROL_PERIOD_RANGE)
    if "goal_radius" in meta:
        c.number("goal_radius", meta["goal_radius"])
    for name in ("source", "created"):
        if name in meta and not isinstance(meta[name], str):
            c.fail(name, meta[name], "a string")
    _check_model(c, model, meta)


def _check_model(c: _MetaCheck, model: dict, meta: dict) -> None:
    """The ModelConfig fields the runtime builds the actor from: those every actor reads here,
    its encoder's in the encoder's check_meta (gtrl_jax/encoders)."""
    m = lambda name: model.get(name)  # noqa: E731
    kind = c.choice("model.encoder", m("encoder"), encoders.names())
    c.choice("model.goal_dim", m("goal_dim"), (2,))
    c.choice("model.action_dim", m("action_dim"), (2,))
    c.int_list("model.actor_hidden", m("actor_hidden"))
    c.number("model.ln_eps", m("ln_eps"))
    if "ln_eps" in meta and meta["ln_eps"] != m("ln_eps"):
        c.fail("ln_eps", meta["ln_eps"], f"equal to model.ln_eps = {m('ln_eps')!r}")
    encoders.get(kind).check_meta(c, model, meta)


# --- what an actor file must hold ---------------------------------------------------------

def expected_shapes(meta: dict) -> dict[str, tuple[int, ...]]:
    """Shape of every actor parameter ('encoder/...', 'actor/...') that the metadata's model
    needs: its encoder's (registry.Encoder.param_shapes) and the actor head's
    (gtrl_jax/networks.py's ActorHead), written out."""
    try:
        cfg = model_config(meta)
        encoder = encoders.find(cfg.encoder)
        if encoder is None:
            raise PolicyFileError(f"unknown encoder {cfg.encoder!r} in the policy metadata")
        shapes = {f"encoder/{name}": tuple(shape)
                  for name, shape in encoder.param_shapes(cfg, image_shape(meta)).items()}
        width = encoder.latent_dim(cfg)
        for i, hidden in enumerate(cfg.actor_hidden):
            shapes.update(_linear(f"actor/hidden_{i}", width, hidden))
            width = hidden
        shapes.update(_linear("actor/mean", width, cfg.action_dim))
        shapes.update(_linear("actor/log_std", width, cfg.action_dim))
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        if isinstance(e, PolicyFileError):
            raise
        raise PolicyFileError(f"the policy metadata is incomplete or malformed "
                              f"({type(e).__name__}: {e})") from None
    return shapes


def _linear(name: str, n_in: int, n_out: int) -> dict:
    return {f"{name}/kernel": (n_in, n_out), f"{name}/bias": (n_out,)}


def validate(meta: dict, arrays: dict, source: str = "policy file") -> None:
    """PolicyFileError unless every parameter the model needs is there, of the right shape,
    floating point and finite (extra arrays are refused too: they mean another model), after
    `check_meta`."""
    check_meta(meta, source)
    want = expected_shapes(meta)
    for name, shape in want.items():
        if name not in arrays:
            raise PolicyFileError(f"{source}: parameter {name!r} is missing (expected shape "
                                  f"{shape} for the model in its metadata)")
        have = tuple(arrays[name].shape)
        if have != shape:
            raise PolicyFileError(f"{source}: parameter {name!r} has shape {have}, expected "
                                  f"{shape} for the model in its metadata (image "
                                  f"{meta.get('image_height')}x{meta.get('image_width')}, "
                                  f"encoder {meta['model'].get('encoder')!r})")
    extra = sorted(set(arrays) - set(want))
    if extra:
        raise PolicyFileError(f"{source}: unexpected parameter(s) {extra[:4]} for the model in "
                              f"its metadata: the weights belong to another model")
    check_finite(arrays, source)


def check_finite(arrays: dict, source: str = "policy file") -> None:
    """PolicyFileError unless every array is floating point and finite."""
    for name, value in arrays.items():
        if not np.issubdtype(value.dtype, np.floating):
            raise PolicyFileError(f"{source}: parameter {name!r} has dtype {value.dtype}, "
                                  f"expected float32")
        if not np.all(np.isfinite(value)):
            raise PolicyFileError(f"{source}: parameter {name!r} holds NaN or inf weights: "
                                  f"refusing to load a policy that would send non-finite "
                                  f"commands")


# --- writing (the writer, gtrl_jax/export.py, stores this payload atomically) ------------

def payload(arrays: dict, meta: dict) -> dict:
    """The arrays of a policy file for `np.savez`: float32 weights and the JSON metadata."""
    check_finite(arrays, "refusing to write a policy file")
    out = {k: np.asarray(v, np.float32) for k, v in arrays.items()}
    out[META_KEY] = np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8)
    return out


__all__ = ["FORMAT", "CIL_FORMAT", "FORMAT_VERSION", "META_KEY", "IMAGE_FIELDS",
           "PolicyFileError", "read", "model_fields", "model_config", "image_shape", "policy_meta",
           "check_meta", "expected_shapes", "validate", "check_finite", "payload", "ACTION_MAPPING",
           "CONTROL_PERIOD_RANGE"]
