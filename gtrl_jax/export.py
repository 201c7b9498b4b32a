"""Export an actor (encoder + head) to a plain `.npz` for `gtrl_jax.inference`, and its JAX twin.

The file holds one float32 array per parameter under its '/'-joined Flax name
('encoder/block_0/qkv/kernel', 'actor/mean/bias', ...) and a `__meta__` entry: UTF-8 JSON
with the format name and version, the full ModelConfig, the image size, channels, frame
stack, goal normaliser λ, the action mapping (v_max, ω_max) and the source checkpoint.
"""
from __future__ import annotations

import dataclasses
import datetime

import numpy as np

from gtrl_jax import inference, policy_file
from gtrl_jax.errors import GTRLError
from gtrl_jax.model_config import ModelConfig


def flatten(tree, prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dict of arrays -> {'a/b/c': np.ndarray}."""
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) or hasattr(value, "items"):
            out.update(flatten(value, name + "/"))
        else:
            out[name] = np.asarray(value, dtype=np.float32)
    return out


def policy_meta(model_cfg: ModelConfig, *, v_max: float, omega_max: float, goal_lambda: float,
                source: str = "") -> dict:
    """Everything the runtime needs besides the weights."""
    return {
        "format": policy_file.FORMAT,
        "format_version": policy_file.FORMAT_VERSION,
        "model": dataclasses.asdict(model_cfg),
        "image_height": model_cfg.image_height,
        "image_width": model_cfg.image_width,
        "channels": model_cfg.channels,
        "frames": model_cfg.frames,
        "ln_eps": model_cfg.ln_eps,
        "gelu": "erf" if model_cfg.gelu_exact else "tanh",
        "goal_lambda": float(goal_lambda),
        "v_max": float(v_max),
        "omega_max": float(omega_max),
        "action_mapping": "v = (a0 + 1) / 2 * v_max; omega = a1 * omega_max",
        "source": str(source),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def export_policy(params, model_cfg: ModelConfig, out_path, *, v_max: float, omega_max: float,
                  goal_lambda: float, source: str = "") -> dict:
    """Write the actor of `params` ({'encoder', 'actor', ...}) to `out_path`; returns the meta."""
    missing = [k for k in ("encoder", "actor") if k not in params]
    if missing:
        raise GTRLError(f"parameters lack {missing}: export needs the actor's 'encoder' and 'actor'")
    for name, value in (("v_max", v_max), ("omega_max", omega_max), ("goal_lambda", goal_lambda)):
        if not (np.isfinite(value) and value > 0):
            raise GTRLError(f"{name} must be a positive number, got {value!r}")
    arrays = flatten({"encoder": params["encoder"], "actor": params["actor"]})
    meta = policy_meta(model_cfg, v_max=v_max, omega_max=omega_max, goal_lambda=goal_lambda,
                       source=source)
    try:
        policy_file.validate(meta, arrays, "refusing to export")
        policy_file.write(out_path, arrays, meta)
    except policy_file.PolicyFileError as e:
        raise GTRLError(str(e)) from None
    return meta


class JaxPolicy:
    """The JAX twin of `inference.Policy`: same `act`/`act_normalized`, from live parameters."""

    def __init__(self, params, model_cfg: ModelConfig, *, v_max: float, omega_max: float):
        import jax

        from gtrl_jax.networks import make_networks

        self.params, self.model_cfg = params, model_cfg
        self.v_max, self.omega_max = float(v_max), float(omega_max)
        nets = make_networks(model_cfg)
        self._act = jax.jit(lambda p, obs: nets.deterministic_action(p, obs)[0])

    @classmethod
    def from_checkpoint(cls, run_dir, chunk: int | None = None, agent: int = 0) -> "JaxPolicy":
        """The twin of `gtrl export --run run_dir --seed agent` (newest chunk by default)."""
        from train.checkpoint import load_agent

        params, cfg, _ = load_agent(run_dir, chunk, agent)
        return cls(params, cfg.model, v_max=cfg.env.v_max, omega_max=cfg.env.omega_max)

    def act_normalized(self, image_stack, goal) -> np.ndarray:
        obs = {"image": np.asarray(image_stack)[None], "goal": np.asarray(goal, np.float32)[None]}
        return np.asarray(self._act(self.params, obs))

    def act(self, image_stack, goal) -> tuple[float, float]:
        return inference.command(self.act_normalized(image_stack, goal), self.v_max, self.omega_max)
