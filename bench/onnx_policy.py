"""ONNX twin of the numpy robot runtime, for an onnxruntime peer comparison on the same weights.

    from onnx_policy import build_onnx, save_onnx       # run from bench/ (a script's folder is on sys.path)
    model = build_onnx("policy.npz", "goal_row")         # onnx.ModelProto, checked
    save_onnx("policy.npz", "policy.onnx", "plain")

The graph computes what `gtrl_jax.runtime.inference.Policy.act_normalized(image, goal)` computes, but
follows the Flax model literally (gtrl_jax/encoders/, networks.py) instead of the runtime's
folded weights: inputs `image` uint8 (H, W, C·K) and `goal` float32 (2,), output `action`
float32 (2,) = tanh(actor mean). Tokens are (T, D) matrices (batch 1, no batch axis).

Variants (GoT and class-token ViT; ConvNet and mean-pool ViT have `plain` only):
- plain:    every block as written (all T query rows);
- goal_row: the runtime's exact shortcut — in the last block only token 0's query row is
            computed (its attention over all T keys, then the MLP of token 0 alone), since the
            actor reads token 0 only.
GELU: `gelu="erf"` writes 0.5·x·(1 + erf(x/√2)) with the Erf op (the pattern onnxruntime's
GeluFusion turns into one Gelu kernel; tanh form for gelu_exact=False), `gelu="op"` the
opset-20 Gelu op. Both are the exact function; the numpy runtime's GELU is a polynomial
fit within 1e-6 of it.
"""
from __future__ import annotations

import json
import math

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

VARIANTS = ("plain", "goal_row")
GELUS = ("erf", "op")


class _Graph:
    """Nodes and initializers under construction; params come from the export by Flax name."""

    def __init__(self, arrays, opset):
        self.arrays, self.opset = arrays, opset
        self.nodes, self.inits, self.scope, self.count = [], {}, "", 0

    def const(self, value, name=None, dtype=np.float32):
        name = name or f"const_{len(self.inits)}"
        self.inits[name] = numpy_helper.from_array(np.asarray(value, dtype), name)
        return name

    def param(self, name):
        if name not in self.arrays:
            raise ValueError(f"policy export is missing parameter {name!r}")
        return name if name in self.inits else self.const(self.arrays[name], name)

    def op(self, op_type, *inputs, outputs=1, **attrs):
        self.count += 1
        base = f"{self.scope}{op_type}_{self.count}"
        outs = [f"{base}:{j}" for j in range(outputs)]
        self.nodes.append(helper.make_node(op_type, list(inputs), outs, name=base, **attrs))
        return outs[0] if outputs == 1 else outs

    # -- layers -----------------------------------------------------------------------------
    def linear(self, x, prefix, bias=True):
        y = self.op("MatMul", x, self.param(prefix + "/kernel"))
        return self.op("Add", y, self.param(prefix + "/bias")) if bias else y

    def layer_norm(self, x, prefix, eps):
        return self.op("LayerNormalization", x, self.param(prefix + "/scale"),
                       self.param(prefix + "/bias"), axis=-1, epsilon=eps)

    def gelu(self, x, exact, form):
        if form == "op":
            return self.op("Gelu", x, approximate="none" if exact else "tanh")
        if exact:  # jax.nn.gelu: x·(erf(x/√2) + 1)/2 (·0.5 is the same float op as /2)
            e = self.op("Erf", self.op("Div", x, self.const(math.sqrt(2.0))))
            return self.op("Mul", self.op("Mul", x, self.op("Add", e, self.const(1.0))),
                           self.const(0.5))
        cube = self.op("Mul", self.op("Pow", x, self.const(3.0)), self.const(0.044715))
        inner = self.op("Mul", self.op("Add", x, cube), self.const(math.sqrt(2.0 / math.pi)))
        cdf = self.op("Mul", self.op("Add", self.op("Tanh", inner), self.const(1.0)), self.const(0.5))
        return self.op("Mul", x, cdf)

    def reshape(self, x, shape):
        return self.op("Reshape", x, self.const(shape, dtype=np.int64))

    def rows(self, x, start, stop):  # x[start:stop] along axis 0
        ints = lambda v: self.const([v], dtype=np.int64)  # noqa: E731
        return self.op("Slice", x, ints(start), ints(stop), ints(0))

    def split(self, x, parts):  # equal parts along the last axis
        attrs = {"num_outputs": parts} if self.opset >= 18 else {}
        return self.op("Split", x, outputs=parts, axis=-1, **attrs)

    def mean_rows(self, x):  # mean over axis 0, keeping it
        if self.opset >= 18:
            return self.op("ReduceMean", x, self.const([0], dtype=np.int64), keepdims=1)
        return self.op("ReduceMean", x, axes=[0], keepdims=1)


def _block(g, x, b, m, goal_row, gelu):
    """Pre-norm block on tokens x (T, D); goal_row: token 0's query row only, returns (1, D)."""
    heads, hd = m["heads"], m["head_dim"]
    inner = heads * hd
    n = g.layer_norm(x, b + "ln1", m["ln_eps"])
    if goal_row:  # the qkv kernel's q columns for row 0, k and v columns for every row
        w = g.arrays[b + "qkv/kernel"]
        q = g.op("MatMul", g.rows(n, 0, 1), g.const(w[:, :inner], b + "qkv/kernel:q"))
        k, v = g.split(g.op("MatMul", n, g.const(w[:, inner:], b + "qkv/kernel:kv")), 2)
        x = g.rows(x, 0, 1)
    else:
        q, k, v = g.split(g.linear(n, b + "qkv", bias=False), 3)
    per_head = lambda t, perm: g.op("Transpose", g.reshape(t, [-1, heads, hd]), perm=perm)  # noqa: E731
    logits = g.op("Div", g.op("MatMul", per_head(q, [1, 0, 2]), per_head(k, [1, 2, 0])),
                  g.const(math.sqrt(hd)))                             # (heads, queries, keys)
    att = g.op("Softmax", logits, axis=-1)
    mixed = g.op("Transpose", g.op("MatMul", att, per_head(v, [1, 0, 2])), perm=[1, 0, 2])
    x = g.op("Add", x, g.linear(g.reshape(mixed, [-1, inner]), b + "out"))
    h = g.gelu(g.linear(g.layer_norm(x, b + "ln2", m["ln_eps"]), b + "mlp_in"),
               m["gelu_exact"], gelu)
    return g.op("Add", x, g.linear(h, b + "mlp_out"))


def _transformer(g, image, goal, m, kind, goal_row, gelu, shape):
    (rows, cols), c = m["grid"], shape[2]
    ph, pw = shape[0] // rows, shape[1] // cols
    g.scope = "encoder/"
    # patchify: (rows·ph, cols·pw, C) -> (rows, cols, ph, pw·C) -> (P, ph·pw·C), row-major;
    # the transpose moves the uint8 pixels (same values, a quarter of the traffic), then /255
    p = g.op("Transpose", g.reshape(image, [rows, ph, cols, pw * c]), perm=[0, 2, 1, 3])
    p = g.op("Cast", g.reshape(p, [rows * cols, ph * pw * c]), to=TensorProto.FLOAT)
    x = g.linear(g.op("Div", p, g.const(255.0)), "encoder/patch_embed")
    pool = "goal" if kind == "got" else m["vit_pool"]
    if kind == "vit" and m["vit_posemb"] == "sincos":
        from gtrl_jax.encoders import sincos_posemb
        x = g.op("Add", x, g.const(sincos_posemb(rows, cols, m["dim"]), "sincos_posemb"))
    if kind == "got":
        x = g.op("Concat", g.linear(g.reshape(goal, [1, 2]), "encoder/goal_token"), x, axis=0)
    elif pool == "cls":
        x = g.op("Concat", g.reshape(g.param("encoder/cls_token"), [1, -1]), x, axis=0)
    if kind == "got" or m["vit_posemb"] == "learned":
        x = g.op("Add", x, g.param("encoder/pos_embed"))
    for i in range(m["blocks"]):
        g.scope = f"encoder/block_{i}/"
        x = _block(g, x, g.scope, m, goal_row and i == m["blocks"] - 1, gelu)
    g.scope = "encoder/"
    readout = g.mean_rows(x) if pool == "mean" else g.rows(x, 0, 1)
    latent = g.layer_norm(readout, "encoder/ln_out", m["ln_eps"])
    if kind == "vit":
        latent = g.op("Concat", latent, g.linear(g.reshape(goal, [1, 2]), "encoder/goal_embed"),
                      axis=-1)
    return latent


def _convnet(g, image, goal, m):
    g.scope = "encoder/"
    pixels = g.op("Div", g.op("Cast", image, to=TensorProto.FLOAT), g.const(255.0))
    x = g.op("Transpose", g.op("Unsqueeze", pixels, g.const([0], dtype=np.int64)), perm=[0, 3, 1, 2])
    for i in range(len(m["conv_channels"])):
        w = g.const(g.arrays[f"encoder/conv_{i}/kernel"].transpose(3, 2, 0, 1),
                    f"encoder/conv_{i}/kernel:oihw")                    # HWIO -> OIHW
        x = g.op("Relu", g.op("Conv", x, w, g.param(f"encoder/conv_{i}/bias"),
                              strides=[m["conv_stride"]] * 2))         # VALID: no padding
    features = g.op("ReduceMean", x, g.const([2, 3], dtype=np.int64), keepdims=0) \
        if g.opset >= 18 else g.op("ReduceMean", x, axes=[2, 3], keepdims=0)
    return g.op("Concat", features, g.linear(g.reshape(goal, [1, 2]), "encoder/goal_embed"), axis=-1)


def build_onnx(npz_path, variant: str = "plain", gelu: str = "erf") -> onnx.ModelProto:
    """The ONNX model of the policy export at npz_path (checked with onnx.checker)."""
    if variant not in VARIANTS or gelu not in GELUS:
        raise ValueError(f"variant must be one of {VARIANTS} and gelu one of {GELUS}")
    with np.load(npz_path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(arrays.pop("__meta__").tobytes().decode("utf-8"))
    m, kind = meta["model"], meta["model"]["encoder"]
    arrays = {k: v.astype(np.float32) for k, v in arrays.items()}
    if variant == "goal_row" and (kind == "convnet" or (kind == "vit" and m["vit_pool"] == "mean")):
        raise ValueError(f"goal_row needs a token-0 readout (GoT, class-token ViT), not {kind!r}")
    opset = 20 if gelu == "op" else 17  # LayerNormalization: 17; Gelu: 20
    g = _Graph(arrays, opset)
    shape = (meta["image_height"], meta["image_width"], meta["channels"] * meta["frames"])
    x = _convnet(g, "image", "goal", m) if kind == "convnet" else \
        _transformer(g, "image", "goal", m, kind, variant == "goal_row", gelu, shape)
    g.scope = "actor/"
    for i in range(len(m["actor_hidden"])):
        x = g.op("Relu", g.linear(x, f"actor/hidden_{i}"))
    g.nodes.append(helper.make_node("Tanh", [g.linear(x, "actor/mean")], ["tanh_mean"], name="actor/Tanh"))
    g.nodes.append(helper.make_node("Reshape", ["tanh_mean", g.const([2], dtype=np.int64)],
                                    ["action"], name="actor/Reshape_out"))
    graph = helper.make_graph(
        g.nodes, f"gtrl_{kind}_{variant}",
        [helper.make_tensor_value_info("image", TensorProto.UINT8, shape),
         helper.make_tensor_value_info("goal", TensorProto.FLOAT, (2,))],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, (2,))],
        initializer=list(g.inits.values()))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)],
                              producer_name="gtrl-jax bench/onnx_policy.py")
    model.ir_version = 8 if opset < 18 else 9
    onnx.checker.check_model(model, full_check=True)
    return model


def save_onnx(npz_path, out_path, variant: str = "plain", gelu: str = "erf"):
    """Build the model of `variant` and write it to out_path; returns out_path."""
    onnx.save_model(build_onnx(npz_path, variant, gelu), out_path)
    return out_path
