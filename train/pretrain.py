"""Imitation pre-training (DIL): regress tanh(actor mean) on the expert's actions.

    result = pretrain(demos, model_cfg, PretrainConfig(), out_dir, kind="got")

Loss: RMSE between tanh(mean) and the expert action (the reference code's criterion), Adam with
global-norm gradient clipping, minibatches drawn without replacement each epoch (the last
partial batch is dropped; shuffling changes it every epoch). The split is 80/20 by EPISODE
(train.demonstrations.split_episodes). Epoch 0 is the untrained model's validation loss; training
stops at `epochs` or after `patience` epochs without a better validation loss, and the
best-validation parameters are kept. Frames live on the device once; stacks are rebuilt per
batch on the device (one gather), so memory is the dataset's frames, not its stacks.

Outputs in out_dir: loss.csv (epoch, train_rmse, val_rmse), loss.png, summary.json and the
policy file: policy.npz in the export format (encoder + actor, what `gtrl train --init` loads)
for got/vit/convnet, or cil.npz for the MultiModal-CIL baseline (gtrl_jax/cil.py).
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import pathlib

import numpy as np

from envs.env_config import from_dict
from gtrl_common import dataclass_flags
from gtrl_common.errors import check
from gtrl_common.errors import GTRLError
from gtrl_common.folders import check_new_folder
from gtrl_jax import encoders
from gtrl_jax.model_config import ModelConfig
from gtrl_jax.runtime import frame_stack

CIL = "cil"   # the MultiModal-CIL baseline (gtrl_jax/cil.py): a policy kind that is no encoder


def kinds() -> tuple[str, ...]:
    """The policy kinds pre-training trains: every registered encoder, and the CIL baseline."""
    return (*encoders.names(), CIL)


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Optimiser, split and stopping rule of imitation pre-training (reference values)."""

    epochs: int = 100
    """Maximum training epochs."""
    patience: int = 10
    """Stop after this many epochs without a better validation RMSE."""
    learning_rate: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 32
    """Minibatch size (capped at the training set size)."""
    grad_clip: float = 10.0
    """Global gradient-norm clip."""
    val_fraction: float = 0.2
    """Fraction of episodes held out for validation."""
    seed: int = 0
    """Seed of the split, the shuffling and the initial parameters."""
    fit_log_std: bool = True
    """Set the actor's log-std head to the best model's per-dimension validation RMSE (a
    constant spread), so a hot-started SAC acts like the imitation policy, not at random."""

    def __post_init__(self):
        for name in ("epochs", "patience", "batch_size"):
            v = getattr(self, name)
            check(isinstance(v, int) and not isinstance(v, bool) and v >= 1,
                  f"PretrainConfig.{name} must be an integer >= 1, got {v!r}")
        for name in ("learning_rate", "grad_clip"):
            v = getattr(self, name)
            check(isinstance(v, (int, float)) and math.isfinite(v) and v > 0,
                  f"PretrainConfig.{name} must be a positive number, got {v!r}")
        check(0.0 < self.val_fraction < 1.0,
              f"PretrainConfig.val_fraction must lie in (0, 1), got {self.val_fraction!r}")


def model_for_demos(demos, kind: str, model_overrides: dict | None = None) -> ModelConfig:
    """The ModelConfig of a `kind` policy with `model_overrides`; it is built for the dataset's
    image shape (`image_shape_of(demos)`), checked here."""
    if kind not in kinds():
        raise GTRLError(f"the policy kind must be one of {list(kinds())}, got {kind!r}")
    model_overrides = dict(model_overrides or {})
    encoder = "convnet" if kind == CIL else kind
    if model_overrides.pop("encoder", encoder) != encoder:
        raise GTRLError(f"model encoder {model_overrides} conflicts with the policy kind {kind!r}")
    cfg = dataclass_flags.replace(ModelConfig(), **model_overrides, encoder=encoder)
    cfg.check_image(image_shape_of(demos))
    return cfg


def image_shape_of(demos) -> tuple[int, int, int]:
    """(H, W, C·K) of the observation stacks of a dataset: its frames with the env's stack."""
    return frame_stack.stack_shape(demos.frames.shape[1:], env_config_of(demos).frames)


def env_config_of(demos):
    """The EnvConfig the dataset was collected with (from its manifest)."""
    raw = demos.manifest.get("env")
    if not isinstance(raw, dict):
        raise GTRLError("the dataset manifest has no env config; collect it again with `gtrl collect`")
    try:
        return from_dict(raw)
    except TypeError as e:
        raise GTRLError(f"the dataset's env config does not match this gtrl version ({e})") from None


def make_policy(kind: str, model_cfg: ModelConfig, image_shape):
    """(object with init/deterministic_action, names of the trained parameter groups)."""
    if kind == CIL:
        from gtrl_jax.cil import CILPolicy  # start-up: gtrl --help imports this module
        return CILPolicy(model_cfg, tuple(image_shape)), ("cil",)
    from gtrl_jax.networks import make_networks  # start-up: gtrl --help imports this module
    return make_networks(model_cfg, image_shape), ("encoder", "actor")


def _batch_obs(frames, stack_idx, goal, idx):
    """On-device observation dict of steps idx: stacks rebuilt from per-step frames."""
    import jax.numpy as jnp  # start-up: gtrl --help imports this module

    image = frame_stack.from_frames(frames[stack_idx[idx]], jnp)   # frames (B, K, H, W, C)
    return {"image": image, "goal": goal[idx]}


def pretrain(demos, model_cfg: ModelConfig, cfg: PretrainConfig, out_dir, kind: str = "got",
             log=print) -> dict:
    """Train, write the outputs (see the module docstring) and return the summary dict."""
    import jax  # start-up: gtrl --help imports this module
    import jax.numpy as jnp
    import optax

    from gtrl_jax.networks import jit_once  # start-up: gtrl --help imports this module
    from train import demonstrations

    if kind not in kinds():
        raise GTRLError(f"the policy kind must be one of {list(kinds())}, got {kind!r}")
    out = pathlib.Path(out_dir)
    check_new_folder(out, f"output folder {out}")
    env_cfg = env_config_of(demos)
    train_idx, val_idx = demonstrations.split_episodes(demos, cfg.val_fraction, cfg.seed)
    bs = min(cfg.batch_size, len(train_idx))
    policy, groups = make_policy(kind, model_cfg, image_shape_of(demos))
    key_init, key_shuffle = jax.random.split(jax.random.PRNGKey(cfg.seed))
    params = {g: p for g, p in policy.init(key_init).items() if g in groups}

    frames = jnp.asarray(demos.frames)
    stack_idx = jnp.asarray(demos.stack_indices(env_cfg.frames), jnp.int32)
    goal = jnp.asarray(demos.goal, jnp.float32)
    action = jnp.asarray(demos.action, jnp.float32)
    tx = optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adam(cfg.learning_rate))
    opt_state = jit_once(tx.init)(params)      # one program, not one per parameter shape

    def sq_err(p, idx):
        pred = policy.deterministic_action(p, _batch_obs(frames, stack_idx, goal, idx))
        return jnp.square(pred - action[idx])

    def rmse(p, idx):
        return jnp.sqrt(jnp.mean(sq_err(p, idx)))

    @jax.jit
    def train_epoch(p, o, batches):
        def step(carry, idx):
            p, o = carry
            loss, grads = jax.value_and_grad(rmse)(p, idx)
            updates, o = tx.update(grads, o, p)
            return (optax.apply_updates(p, updates), o), loss
        (p, o), losses = jax.lax.scan(step, (p, o), batches)
        return p, o, losses.mean()

    n_val_batches = -(-len(val_idx) // bs)
    val_pad = np.zeros(n_val_batches * bs, np.int32)
    val_pad[:len(val_idx)] = val_idx
    val_mask = np.zeros(n_val_batches * bs, np.float32)
    val_mask[:len(val_idx)] = 1.0
    val_batches = jnp.asarray(val_pad.reshape(n_val_batches, bs))
    val_masks = jnp.asarray(val_mask.reshape(n_val_batches, bs))

    @jax.jit
    def val_mse_per_dim(p):
        def one(total, xs):
            idx, m = xs
            return total + jnp.sum(sq_err(p, idx) * m[:, None], axis=0), None
        total, _ = jax.lax.scan(one, jnp.zeros(action.shape[1]), (val_batches, val_masks))
        return total / len(val_idx)

    def val_rmse(p):
        return jnp.sqrt(jnp.mean(val_mse_per_dim(p)))

    n_batches = len(train_idx) // bs
    train_idx = jnp.asarray(train_idx, jnp.int32)
    host = lambda t: jax.tree_util.tree_map(np.asarray, t)
    untrained = float(val_rmse(params))
    rows = [{"epoch": 0, "train_rmse": math.nan, "val_rmse": untrained}]
    best, best_epoch, best_params, since = untrained, 0, host(params), 0
    log(f"gtrl pretrain: {kind}, {len(train_idx)} train / {len(val_idx)} val steps, "
        f"batch {bs}; untrained val RMSE {untrained:.4f}")
    for epoch in range(1, cfg.epochs + 1):
        perm = jax.random.permutation(jax.random.fold_in(key_shuffle, epoch), train_idx)
        batches = perm[:n_batches * bs].reshape(n_batches, bs)
        params, opt_state, train_loss = train_epoch(params, opt_state, batches)
        val = float(val_rmse(params))
        rows.append({"epoch": epoch, "train_rmse": float(train_loss), "val_rmse": val})
        if not math.isfinite(val):
            raise GTRLError(f"validation loss became {val} at epoch {epoch}; lower the learning rate")
        if val < best:
            best, best_epoch, best_params, since = val, epoch, host(params), 0
        else:
            since += 1
        if epoch % 10 == 0 or epoch == 1:
            log(f"  epoch {epoch}: train {float(train_loss):.4f}, val {val:.4f} (best {best:.4f} @ {best_epoch})")
        if since >= cfg.patience:
            break
    if cfg.fit_log_std and "actor" in best_params:
        best_params = fit_log_std(best_params, np.asarray(val_mse_per_dim(best_params)),
                                  model_cfg)
    out.mkdir(parents=True, exist_ok=True)
    _write_curve(out, rows)
    if kind == CIL:
        from gtrl_jax import cil  # start-up: gtrl --help imports this module
        policy_path = out / "cil.npz"
        cil.save(best_params, model_cfg, policy_path, env_cfg)
    else:
        from gtrl_jax.export import export_policy  # start-up: gtrl --help imports this module
        policy_path = out / "policy.npz"
        export_policy(best_params, model_cfg, policy_path, env_cfg, source=f"gtrl pretrain "
                      f"{kind} (demos {demos.manifest.get('world')}, best epoch {best_epoch})")
    summary = {"kind": kind, "policy": str(policy_path), "epochs_run": rows[-1]["epoch"],
               "best_epoch": best_epoch, "best_val_rmse": best, "untrained_val_rmse": untrained,
               "train_steps": int(len(train_idx)), "val_steps": int(len(val_idx)),
               "world": demos.manifest.get("world"), "config": dataclasses.asdict(cfg),
               "model": dataclasses.asdict(model_cfg), "image_shape": list(image_shape_of(demos))}
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=1))
    os.replace(tmp, out / "summary.json")
    return summary


def fit_log_std(params: dict, mse_per_dim: np.ndarray, model_cfg: ModelConfig) -> dict:
    """params with the actor's log-std head set to log(per-dimension RMSE): a constant spread
    (kernel 0) that matches how far the imitation policy's actions fall from the expert's on
    held-out episodes (the RMSE in action space bounds the pre-tanh σ from below, since
    tanh' <= 1). The reference code leaves this head untrained, so SAC's first actions from a
    pre-trained actor are nearly uniform noise (σ ~ 1): the GTRL hot start is lost."""
    log_std = np.clip(0.5 * np.log(np.maximum(mse_per_dim, 1e-8)), model_cfg.log_std_min,
                      model_cfg.log_std_max).astype(np.float32)
    head = params["actor"]["log_std"]
    actor = {**params["actor"], "log_std": {"kernel": np.zeros_like(head["kernel"]),
                                            "bias": log_std.reshape(head["bias"].shape)}}
    return {**params, "actor": actor}


def _write_curve(out: pathlib.Path, rows: list[dict]) -> None:
    with open(out / "loss.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["epoch", "train_rmse", "val_rmse"])
        w.writeheader()
        w.writerows(rows)
    import matplotlib  # start-up: matplotlib only when plotting
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # start-up: matplotlib only when plotting

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ep = [r["epoch"] for r in rows]
    ax.plot(ep[1:], [r["train_rmse"] for r in rows[1:]], label="train")
    ax.plot(ep, [r["val_rmse"] for r in rows], label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("RMSE of tanh(mean) vs expert")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=100)
    plt.close(fig)


__all__ = ["PretrainConfig", "pretrain", "model_for_demos", "env_config_of", "image_shape_of",
           "make_policy", "kinds", "CIL"]
