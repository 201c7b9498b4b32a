"""Parameter counts and per-sample compute of the networks, measured from the real programs.

Conventions (the paper's "36.9 M FLOPs" is really a multiply-accumulate count):
- MACs: multiply-accumulates of every matrix product and convolution (dense layers, patch
  embedding, q k^T, attention x v, convs), counted exactly from the shapes of the
  `dot_general` / `conv_general_dilated` operations in the function's jaxpr, batch size 1.
  This is the number thop/ptflops-style tools report as "FLOPs".
- FLOPs (XLA): `jax.jit(f).lower(...).compile().cost_analysis()["flops"]` for batch size 1.
  XLA's HLO cost model counts 2 flops per MAC in dots/convolutions (multiply + add) plus one
  flop per element of every elementwise op (bias adds, residuals, LayerNorm, softmax, ReLU,
  GELU's polynomial parts, the /255); transcendental ops (exp, erf, tanh, log) are counted
  separately as "transcendentals". So FLOPs ~= 2 * MACs + elementwise work, and FLOPs / 2 is
  the MAC count of the matmul part only approximately. XLA may fuse or simplify ops; the
  count is for the optimised CPU/GPU program, so it can differ slightly between backends.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from gtrl_jax import encoders
from gtrl_jax.encoders.flax_layers import dummy_observation
from gtrl_jax.networks import ModelConfig, Networks, make_networks


def count_params(tree) -> int:
    """Number of scalars in a pytree of arrays (or of jax.ShapeDtypeStruct, from eval_shape)."""
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(tree)))


def param_breakdown(tree, depth: int = 1) -> dict[str, int]:
    """Parameter count per '/'-joined key path, cut at `depth` levels."""
    out: dict[str, int] = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        names = [str(getattr(p, "key", getattr(p, "idx", p))) for p in path][:depth]
        key = "/".join(names)
        out[key] = out.get(key, 0) + math.prod(leaf.shape)
    return out


def _sub_jaxprs(value):
    """Jaxprs nested in an equation parameter (pjit, custom_jvp/vjp, cond branches, ...)."""
    if hasattr(value, "eqns"):
        yield value
    elif hasattr(value, "jaxpr") and hasattr(value.jaxpr, "eqns"):
        yield value.jaxpr
    elif isinstance(value, (tuple, list)):
        for v in value:
            yield from _sub_jaxprs(v)


def _jaxpr_macs(jaxpr) -> int:
    total = 0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            lhs, rhs = (v.aval.shape for v in eqn.invars)
            (_, rhs_contract), (_, rhs_batch) = eqn.params["dimension_numbers"]
            rhs_free = [d for i, d in enumerate(rhs) if i not in rhs_contract and i not in rhs_batch]
            # batch * lhs_free * contract * rhs_free = prod(lhs) * prod(rhs_free)
            total += math.prod(lhs) * math.prod(rhs_free)
        elif name == "conv_general_dilated":
            rhs = eqn.invars[1].aval.shape
            out = eqn.outvars[0].aval.shape
            out_features = rhs[eqn.params["dimension_numbers"].rhs_spec[0]]
            # every output element costs (in_features / groups) * kernel_h * kernel_w MACs
            total += math.prod(out) * (math.prod(rhs) // out_features)
        elif name == "while":
            raise ValueError("MAC counting cannot bound a while loop")
        factor = eqn.params.get("length", 1) if name == "scan" else 1
        for value in eqn.params.values():
            for sub in _sub_jaxprs(value):
                total += factor * _jaxpr_macs(sub)
    return total


def count_macs(fn, *args) -> int:
    """Exact multiply-accumulates of the matrix products and convolutions in fn(*args)."""
    return _jaxpr_macs(jax.make_jaxpr(fn)(*args).jaxpr)


def xla_cost(fn, *args) -> dict[str, float]:
    """XLA's cost analysis of the compiled fn(*args): flops, transcendentals, bytes accessed."""
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax returned one dict per device program
        cost = cost[0]
    return {"flops": float(cost.get("flops", 0.0)),
            "transcendentals": float(cost.get("transcendentals", 0.0)),
            "bytes_accessed": float(cost.get("bytes accessed", 0.0))}


def measure(fn, *args) -> dict[str, float]:
    """MACs (jaxpr) and XLA FLOPs/transcendentals of one call."""
    return {"macs": count_macs(fn, *args), **xla_cost(fn, *args)}


def actor_size(cfg: ModelConfig, image_shape: tuple[int, int, int]) -> dict[str, int]:
    """{"params", "macs"} of the actor (encoder + head, batch 1), from shapes and the jaxpr
    alone: nothing is compiled (the ablation's table needs only these two numbers)."""
    nets: Networks = make_networks(cfg, image_shape)
    params = jax.eval_shape(nets.init, jax.random.PRNGKey(0))
    obs = dummy_observation(cfg, nets.image_shape, batch=1)
    return {"params": count_params(params["encoder"]) + count_params(params["actor"]),
            "macs": count_macs(nets.policy, params, obs)}


def model_complexity(cfg: ModelConfig, image_shape: tuple[int, int, int], seed: int = 0) -> dict:
    """Parameter counts and per-sample (batch 1) compute of encoder, actor and critic for
    images of (H, W, C·K) = image_shape."""
    nets: Networks = make_networks(cfg, image_shape)
    params = nets.init(jax.random.PRNGKey(seed))
    obs = dummy_observation(cfg, nets.image_shape, batch=1)
    action = jnp.zeros((1, cfg.action_dim), jnp.float32)
    n = {k: count_params(v) for k, v in params.items()}
    shared = cfg.critic_layout == "shared"
    critic_params = n["critic"] + (0 if shared else n["critic_encoder"])
    latent = jnp.zeros((1, nets.latent_dim), jnp.float32)
    compute = {
        "encoder": measure(lambda p, o: nets.encode(p, o), params, obs),
        "actor": measure(lambda p, o: nets.policy(p, o), params, obs),
        # Shared layout: the Q heads on an already computed latent (the encoder is the actor's);
        # separate layout: obs -> critic encoder -> twin Q heads.
        "critic": (measure(lambda p, z, a: nets.critic(p, None, a, latent=z), params, latent, action)
                   if shared else measure(lambda p, o, a: nets.critic(p, o, a), params, obs, action)),
    }
    if encoders.get(cfg.encoder).attention:
        # The encoder computes its last block for the readout token alone (the other tokens
        # never reach the latent); the attention maps need every token through every block,
        # as the paper's model is written and counted.
        compute["encoder_all_tokens"] = measure(
            lambda p, o: nets.encode(p, o, return_attention=True)[0], params, obs)
    return {
        "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
        "image_shape": list(nets.image_shape),
        "params": {
            "encoder": n["encoder"],
            "actor_head": n["actor"],
            "actor": n["encoder"] + n["actor"],
            "critic_encoder": 0 if shared else n["critic_encoder"],
            "critic_heads": n["critic"],
            "critic": critic_params,
            "total": sum(n.values()),
        },
        "encoder_breakdown": param_breakdown(params["encoder"]),
        "per_sample": compute,
        "convention": ("macs: multiply-accumulates of all matmuls/convs from the jaxpr (what "
                       "thop-style tools call FLOPs); flops: XLA cost analysis = 2 per MAC + "
                       "1 per elementwise op; transcendentals counted separately; batch 1"),
    }


def _m(x: float) -> str:
    return f"{x / 1e6:8.3f} M"


def format_report(report: dict) -> str:
    """Human-readable table of `complexity.model_complexity`'s report."""
    cfg, p, c = report["config"], report["params"], report["per_sample"]
    h, w, ck = report["image_shape"]
    lines = [
        f"model {cfg['encoder']}: image {h}x{w} (HxW) x {ck} channels (frames x colours), "
        f"grid {cfg['grid'][0]}x{cfg['grid'][1]}, "
        f"D={cfg['dim']}, {cfg['blocks']} blocks x {cfg['heads']} heads x {cfg['head_dim']}, "
        f"MLP {cfg['mlp_dim']}, critic layout {cfg['critic_layout']}"
        + (f" ({cfg['critic_encoder']} critic encoder)" if cfg["critic_layout"] == "separate" else ""),
        "",
        f"{'part':<34}{'params':>12}{'MACs':>14}{'XLA FLOPs':>14}",
    ]
    rows = [("encoder (obs -> latent)", p["encoder"], c["encoder"]),
            ("actor (obs -> mean, log_std)", p["actor"], c["actor"]),
            ("  of which actor head", p["actor_head"], None),
            *([("encoder, all tokens (attention)", p["encoder"],
                c["encoder_all_tokens"])] if "encoder_all_tokens" in c else []),
            ("critic" + (" heads (latent, a -> q1, q2)" if cfg["critic_layout"] == "shared"
                         else " (obs, a -> q1, q2)"), p["critic"], c["critic"])]
    for name, n, cost in rows:
        macs = _m(cost["macs"]) if cost else ""
        flops = _m(cost["flops"]) if cost else ""
        lines.append(f"{name:<34}{n:>12,}{macs:>14}{flops:>14}")
    lines.append(f"{'all trainable parameters':<34}{p['total']:>12,}")
    lines += ["", "encoder parameters by module:"]
    lines += [f"  {k:<32}{v:>12,}" for k, v in report["encoder_breakdown"].items()]
    lines += ["", "per single-sample forward pass; " + report["convention"]]
    return "\n".join(lines)
