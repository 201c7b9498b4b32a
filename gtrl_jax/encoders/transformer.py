"""What GoT and ViT share: the transformer over image patches, in numpy (numpy + stdlib only).

Tokens x_0 (token 0 GoT's goal token or ViT's class token, then the P = rows·cols patch
embeddings E p, plus position embeddings), then per block
    x = x + Out(MSA(LN1 x)),  x = x + W2 GELU(W1 LN2 x)
with MSA: [q | k | v] = x Wqkv (no bias; q, k, v each heads·head_dim wide, head h uses columns
h·head_dim:(h+1)·head_dim of each), A_h = softmax(q_h k_hᵀ / √head_dim) over keys,
out = concat_h(A_h v_h) Wout + b. The Flax block is gtrl_jax/encoders/flax_layers.py's `Block`.

Patches (the Flax `patchify`, the numpy runtime and the reference forward agree): the image is
cut into grid = (rows, cols) patches of (ph, pw) = (H // rows, W // cols) pixels, numbered
row-major (patch r·cols + c covers rows r·ph.., cols c·pw..), each flattened in (ph, pw, C·K)
order: the reference code's einops 'b c (h p1) (w p2) -> b (h w) (p1 p2 c)'.

ModelConfig fields read: grid, dim, blocks, heads, head_dim, mlp_dim, ln_eps, gelu_exact.

Fold once (`fold_tokens`, `fold_block`, `fold_readout_norm`): exact algebra, in float64, for
the robot runtime's fast pass (`FoldedTransformer`; the plain float64 pass is
gtrl_jax/runtime/reference_forward.py, and the tests hold the two together):
- 1/255 is folded into the patch embedding;
- every LayerNorm's scale and bias are folded into the layer after it (a trailing 1 column of
  its normalised input carries the bias);
- the residual stream is kept centred (each token's mean over D is 0: the weights writing into
  it have their mean over D removed), so a LayerNorm is x / sqrt(mean(x²) + eps);
- attention is multiplied out per head: logits n A_h nᵀ with A_h = Q_h K_hᵀ/√head_dim and output
  Σ_h softmax(·) n M_h with M_h = V_h O_h — (D+1)-wide products, no q/k/v and no output
  projection; the softmax may skip its max shift when a bound computed here shows every logit
  within ±60;
- GELU(h) = ½h + ½|h|·tanh(R(|h|)): the linear half of the MLP becomes one small product
  n (½ W_in W_out), the odd half's scale α (R monic) rides on W_in / W_out;
- ln_out's scale and bias go into the actor's first layer.
Run-time shortcuts: GELU's odd half as 15 in-place passes over the (tokens × mlp_dim)
activation (`odd_gelu_`; |error| < 1e-6 for the erf GELU), and the last block computing
token 0's row only when only that token reaches the latent (GoT, class-token ViT).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from gtrl_jax.encoders.registry import check, linear_shapes, norm_shapes

# --- sizes -----------------------------------------------------------------------------------

def num_patches(cfg) -> int:
    return cfg.grid[0] * cfg.grid[1]


def check_grid(cfg, image_shape) -> None:
    """GTRLError unless the patch grid divides the image (H, W, C·K)."""
    h, w, _ = image_shape
    rows, cols = cfg.grid
    check(h % rows == 0 and w % cols == 0,
          f"image {h}x{w} (HxW) is not divisible by the patch grid {rows}x{cols} "
          f"(rows x cols): pick grid rows dividing {h} and cols dividing {w}")


def check_meta(c, model: dict, meta: dict) -> None:
    """The policy-file checks of the transformer's fields (registry.Encoder.check_meta)."""
    m = model.get
    for name in ("dim", "blocks", "heads", "head_dim", "mlp_dim"):
        c.integer(f"model.{name}", m(name))
    rows, cols = c.int_list("model.grid", m("grid"), 2)
    h, w = meta["image_height"], meta["image_width"]
    if h % rows or w % cols:
        c.fail("model.grid", m("grid"), f"a patch grid dividing the {h}x{w} image")
    exact = c.choice("model.gelu_exact", m("gelu_exact"), (True, False))
    if "gelu" in meta and meta["gelu"] != ("erf" if exact else "tanh"):
        c.fail("gelu", meta["gelu"], f"{'erf' if exact else 'tanh'} (model.gelu_exact = {exact})")


def patch_embed_shapes(cfg, image_shape) -> dict:
    rows, cols = cfg.grid
    patch_dim = (image_shape[0] // rows) * (image_shape[1] // cols) * image_shape[2]
    return linear_shapes("patch_embed", patch_dim, cfg.dim)


def block_shapes(cfg) -> dict:
    """Parameter shapes of the blocks and of ln_out."""
    d, inner, shapes = cfg.dim, cfg.heads * cfg.head_dim, {}
    for i in range(cfg.blocks):
        b = f"block_{i}"
        shapes.update(norm_shapes(f"{b}/ln1", d))
        shapes.update(linear_shapes(f"{b}/qkv", d, 3 * inner, bias=False))
        shapes.update(linear_shapes(f"{b}/out", inner, d))
        shapes.update(norm_shapes(f"{b}/ln2", d))
        shapes.update(linear_shapes(f"{b}/mlp_in", d, cfg.mlp_dim))
        shapes.update(linear_shapes(f"{b}/mlp_out", cfg.mlp_dim, d))
    shapes.update(norm_shapes("ln_out", d))
    return shapes


# --- folding (float64 algebra, float32 storage) ---------------------------------------------

# GELU(x) = ½(x + |x|·tanh(|x|·P(|x|))), tanh being odd. Exact (erf) GELU: P of degree 6, a
# weighted minimax fit of atanh(erf(x/√2))/x, evaluated in float32: |error| < 1e-6 against the
# float64 erf GELU (tests/test_export.py); atanh∘erf grows like x·|x|, so a polynomial in |x|
# (not x²) converges fast. tanh GELU (jax.nn.gelu(approximate=True)):
# P(u) = √(2/π)(1 + 0.044715 u²). Coefficients from the constant term up.
GELU_P = {
    True: (7.977850322e-01, 5.285837335e-04, 3.541264583e-02, 5.538990444e-04,
           7.663658122e-05, -2.585458901e-04, 3.380419703e-05),
    False: (math.sqrt(2.0 / math.pi), 0.0, 0.044715 * math.sqrt(2.0 / math.pi)),
}


def gelu_odd_part(exact: bool):
    """(α, r) with |x|·tanh(|x|·P(|x|)) = (1/α)·|y|·tanh(R(|y|)) for y = αx, where
    R(u) = u^(m+1) + r[0]·u^m + … + r[-1]·u is monic: α = c_m^(1/(m+1)) scales the input
    (folded into the layer before), so Horner's first step is an add, not a multiply."""
    c = GELU_P[exact]
    m = len(c) - 1
    alpha = c[m] ** (1.0 / (m + 1))
    r = tuple(np.float32(c[k] / alpha ** (k + 1)) for k in range(m - 1, -1, -1))
    return alpha, r


def fold_norm(scale, bias, kernel, kernel_bias=None):
    """Weights acting on normalize(x) with a trailing 1 column: LayerNorm(x) @ kernel + b
    = [normalize(x), 1] @ [[scale ⊙ kernel], [bias @ kernel + b]] (exact algebra)."""
    scale, bias, kernel = (np.asarray(a, np.float64) for a in (scale, bias, kernel))
    b = bias @ kernel + (0.0 if kernel_bias is None else np.asarray(kernel_bias, np.float64))
    return np.concatenate([scale[:, None] * kernel, b[None]])  # float64: callers fold on


def centre(w, axis=-1):
    """w minus its mean over `axis` (the D outputs of a layer writing into the residual
    stream), computed in float64, stored float32."""
    w = np.asarray(w, np.float64)
    return np.ascontiguousarray(w - w.mean(axis=axis, keepdims=True), np.float32)


def fold_tokens(cfg, p: dict, first=None, pos=None, patch_add=None) -> dict:
    """The FoldedTransformer fields of the token stream and the blocks. p: the float32
    parameters; first: token 0's additive term (GoT's goal-token bias, ViT's class token) or
    None (no token 0); pos: the learned position embedding over all rows, or None; patch_add:
    a fixed term of the patch rows (ViT's sin-cos embedding), or None."""
    alpha, gelu_r = gelu_odd_part(bool(cfg.gelu_exact))
    rows, cols = cfg.grid
    # The residual stream is kept centred (every token's mean over D is 0): LayerNorm ignores
    # a token's mean, so every weight that writes into the stream has its mean over the D
    # outputs removed (centre) and the LayerNorms skip their centring.
    patch_w = centre(p["patch_embed/kernel"] / 255.0)
    dim = patch_w.shape[1]
    # Every additive term of the input tokens in one array (`add`): row 0 `first`, the patch
    # rows the embedding bias (+ patch_add), then the position embedding over all rows.
    add = np.tile(p["patch_embed/bias"], (rows * cols, 1))
    if patch_add is not None:
        add += patch_add
    if first is not None:
        add = np.concatenate([first[None], add])
    if pos is not None:
        add += pos
    return dict(eps=float(cfg.ln_eps), heads=cfg.heads, rows=rows, cols=cols,
                prefix=int(first is not None), gelu_r=gelu_r, patch_w=patch_w,
                token_add=centre(add),
                blocks=[fold_block(p, f"block_{i}/", dim, cfg.heads, cfg.head_dim, alpha)
                        for i in range(cfg.blocks)])


def fold_block(p: dict, b: str, dim: int, heads: int, hd: int, alpha: float) -> dict:
    """One block's weights, multiplied out in float64 (exact algebra, float32 storage).

    Attention: with n = [normalize(x), 1] and per head h the folded query/key/value weights
    Q_h, K_h, V_h ((D+1) × head_dim) and output rows O_h (head_dim × D), the logits are
    n A_h nᵀ with A_h = Q_h K_hᵀ / √head_dim and the output is Σ_h softmax(…) n M_h with
    M_h = V_h O_h: (D+1)-wide products in place of head_dim-wide ones (D + 1 < head_dim in the
    default model) and no output projection.
    MLP: GELU(h) = ½(h + |h|·tanh(…)), so GELU(h) O + b = n (½ W O) + odd(αh) O/(2α) + b: the
    linear half is one small product, the scale α of gelu_odd_part rides on W."""
    inner = heads * hd
    f64 = lambda name: p[name].astype(np.float64)  # noqa: E731
    qkv = fold_norm(p[b + "ln1/scale"], p[b + "ln1/bias"], p[b + "qkv/kernel"])
    q, k, v = (qkv[:, j * inner:(j + 1) * inner].reshape(dim + 1, heads, hd) for j in range(3))
    out_w = f64(b + "out/kernel").reshape(heads, hd, dim)
    logits = np.einsum("ihc,jhc->hij", q, k) / math.sqrt(hd)   # A_h[i, j] at [h, i, j]
    values = np.einsum("ihc,hcd->ihd", v, out_w)                # M_h[i, d] at [i, h, d]
    w_in = fold_norm(p[b + "ln2/scale"], p[b + "ln2/bias"], p[b + "mlp_in/kernel"],
                     p[b + "mlp_in/bias"])
    w_out = f64(b + "mlp_out/kernel")
    # Biases ride on n's ones column: the output bias split over the heads (each head's
    # attention weights sum to 1), the MLP's output bias on its linear half.
    values[dim] += f64(b + "out/bias") / heads
    linear = 0.5 * w_in @ w_out
    linear[dim] += f64(b + "mlp_out/bias")
    # |logit| = |n A_h nᵀ| ≤ ‖n‖² ‖A_h‖₂ ≤ (D + 1) ‖A_h‖₂: the softmax may skip its max shift
    # when that bound is safe for exp in float32 (decided once per model).
    bound = (dim + 1) * max(np.linalg.norm(a, 2) for a in logits)
    f32 = lambda a: np.ascontiguousarray(a, np.float32)  # noqa: E731
    return dict(
        # n @ keys = [n A_hᵀ] at (token, head, ·); query_row: n_0 @ query_row = [n_0 A_h]
        keys=f32(logits.transpose(2, 0, 1).reshape(dim + 1, heads * (dim + 1))),
        query_row=f32(logits.transpose(1, 0, 2).reshape(dim + 1, heads * (dim + 1))),
        values=centre(values).reshape(dim + 1, heads * dim),   # n @ values = [n M_h]
        softmax_shift=bool(bound > 60.0),
        mlp_in=f32(w_in * alpha),
        mlp_linear=centre(linear),
        mlp_out=centre(w_out / (2.0 * alpha)))


def fold_readout_norm(p: dict, actor_first: tuple) -> tuple:
    """The actor's first (kernel, bias) with ln_out's scale and bias folded into the rows that
    read the normalised readout (its first D inputs)."""
    scale, bias = p["ln_out/scale"], p["ln_out/bias"]
    w, b = actor_first
    w_img = w[:scale.shape[0]]
    return (np.concatenate([scale[:, None] * w_img, w[scale.shape[0]:]]).astype(np.float32),
            (b + bias @ w_img).astype(np.float32))


# --- the fast forward pass (float32) ----------------------------------------------------------

def odd_gelu_(y, r, p):
    """y ← |y|·tanh(R(|y|)) in place (p: a work array of y's shape). The passes over the
    (tokens × mlp_dim) activation are where the runtime spends its time: 15 for erf GELU."""
    u = np.abs(y, out=y)
    if r[0] == 0:
        np.multiply(u, u, out=p)
    else:
        np.add(u, r[0], out=p)
        p *= u
    for c in r[1:]:
        if c != 0:
            p += c
        p *= u
    np.tanh(p, out=p)
    u *= p
    return u


class OnesColumn:
    """Reused float32 (rows, width) arrays whose last column is 1: the [normalize(x), 1]
    inputs of the layers that carry a folded LayerNorm bias."""

    def __init__(self):
        self.by_shape = {}

    def get(self, rows: int, width: int):
        if (rows, width) not in self.by_shape:
            a = np.empty((rows, width), np.float32)
            a[:, -1] = 1.0
            self.by_shape[rows, width] = a
        return self.by_shape[rows, width]


def normalize(x, eps, mean_vec, out=None):
    """x / sqrt(mean(x²) + eps) over the last axis: the LayerNorm of a token whose mean is
    already 0 (the runtime keeps its residual stream centred), scale and bias folded into the
    next layer (written into out[..., :-1] when given). The mean is a product with
    mean_vec = full(D, 1/D): numpy's reductions over a short last axis are slower."""
    std = np.sqrt((x * x) @ mean_vec + np.float32(eps))
    if out is None:
        return x / std[..., None]
    np.divide(x, std[..., None], out=out[..., :-1])
    return out


def softmax_(x, axis, shift: bool = True):
    """Softmax along `axis`, in place; `shift=False` skips subtracting the max, for logits
    known to lie in [-60, 60] (exp neither overflows nor leaves the normal range)."""
    if shift:
        x -= x.max(axis=axis, keepdims=True)
    np.exp(x, out=x)
    x /= x.sum(axis=axis, keepdims=True)
    return x


@dataclasses.dataclass
class FoldedTransformer:
    """The folded token stream and blocks (`fold_tokens`) and the fast pass over them; GoT and
    ViT add their goal weights and `encode`. Reuses work buffers between calls (for speed), so
    one serves one thread."""
    eps: float
    heads: int
    rows: int
    cols: int
    prefix: int                   # 1 with a goal/class token at index 0
    gelu_r: tuple
    patch_w: np.ndarray           # (ph·pw·C·K, D), 1/255 folded in, centred
    token_add: np.ndarray         # (prefix + P, D): every additive term of the input tokens
    blocks: list                  # fold_block's dicts

    def __post_init__(self):
        dim = self.patch_w.shape[1]
        self._normed = OnesColumn()
        self._mean_vec = np.full(dim, 1.0 / dim, np.float32)  # token means as a product
        self._tokens = np.zeros((self.prefix + self.rows * self.cols, dim), np.float32)
        # One work array, reused by every call (fresh half-megabyte arrays per call cost
        # page faults), holds first the float32 patches, then the MLP activation and its GELU
        # work array: sharing it keeps the per-call working set (and cache misses) smaller.
        hidden = 2 * self._tokens.shape[0] * self.blocks[0]["mlp_in"].shape[1]
        self._work = np.empty(max(hidden, self.patch_w.size // dim * self.rows * self.cols),
                              np.float32)

    def embed_patches(self, image):
        """The patch rows of the token buffer: (patches, ph·pw·C·K) float32 patches (one
        converting copy, row-major) times the patch embedding; returns the token buffer."""
        h, w, c = image.shape
        ph, row = h // self.rows, w // self.cols * c
        out = self._work[:self.rows * self.cols * ph * row].reshape(self.rows, self.cols, ph, row)
        np.copyto(out, image.reshape(self.rows, ph, self.cols, row).transpose(0, 2, 1, 3))
        np.matmul(out.reshape(self.rows * self.cols, ph * row), self.patch_w,
                  out=self._tokens[self.prefix:])
        return self._tokens

    def run_blocks(self, tokens, readout_only: bool):
        """tokens + token_add through every block; `readout_only`: the last block computes
        token 0's row alone (returns (1, D) then)."""
        x = tokens + self.token_add
        last = len(self.blocks) - 1
        for i, blk in enumerate(self.blocks):
            x = self._block(x, blk, first_only=readout_only and i == last)
        return x

    def normalize(self, x):
        """A centred token's LayerNorm (its scale and bias are folded into the actor)."""
        return normalize(x, self.eps, self._mean_vec)

    def _block(self, x, blk, first_only: bool):
        t, d = x.shape
        heads = self.heads
        n = normalize(x, self.eps, self._mean_vec, self._normed.get(t, d + 1))
        # Every attention array is key-major, (key, head, ·): the products are plain 2-D
        # matmuls, the softmax reduces over the leading axis, and the output comes out
        # token-major (both faster in numpy than per-head stacks).
        values = n @ blk["values"]                                    # (key, (head, d))
        if first_only:  # token 0's query row only
            logits = n @ (n[0] @ blk["query_row"]).reshape(heads, d + 1).T   # (key, head)
            x = x[:1]
        else:
            logits = (n @ blk["keys"]).reshape(t * heads, d + 1) @ n.T       # ((key, head), query)
        att = softmax_(logits.reshape(t, -1), axis=0, shift=blk["softmax_shift"])
        x = x + att.reshape(t * heads, -1).T @ values.reshape(t * heads, d)
        tq = x.shape[0]
        n = normalize(x, self.eps, self._mean_vec, self._normed.get(tq, d + 1))
        # The (tokens × mlp_dim) activation goes into reused buffers: fresh ones per call
        # cost page faults comparable to the matmul itself.
        w_in = blk["mlp_in"]
        h, p = self._work[:2 * tq * w_in.shape[1]].reshape(2, tq, w_in.shape[1])
        odd_gelu_(np.matmul(n, w_in, out=h), self.gelu_r, p)
        return x + h @ blk["mlp_out"] + n @ blk["mlp_linear"]
