"""Transformer building blocks with layer-stacked parameters.

Each block type keeps its per-layer weights stacked along a leading depth axis
and runs its layers with ``jax.lax.scan``: an 18-layer model then compiles as
one layer, which is what keeps the pi05 preset's compile time, and the tiny
preset's test time, small. The NNX modules only own the parameters; the math is
in plain functions of a ``dict`` of arrays so the prefix, the cached expert and
the uncached joint forward can share it.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

__all__ = [
    "rms_norm",
    "layer_norm",
    "rope",
    "attention",
    "dense",
    "fuse_projections",
    "pair_lora",
    "GemmaBlocks",
    "ViTBlocks",
    "sinusoidal_embedding",
]

_NEG = -2.3819763e38  # large negative (not -inf) so a fully masked row stays finite


def rms_norm(x, scale):
    """Gemma RMSNorm: x / rms(x) * (1 + scale), computed in float32."""
    xf = x.astype(jnp.float32)
    y = xf * jax.lax.rsqrt(jnp.mean(xf * xf, axis=-1, keepdims=True) + 1e-6)
    return (y * (1.0 + scale.astype(jnp.float32))).astype(x.dtype)


def layer_norm(x, scale, bias):
    xf = x.astype(jnp.float32)
    mu = jnp.mean(xf, axis=-1, keepdims=True)
    var = jnp.mean((xf - mu) ** 2, axis=-1, keepdims=True)
    y = (xf - mu) * jax.lax.rsqrt(var + 1e-6)
    return (y * scale.astype(jnp.float32) + bias.astype(jnp.float32)).astype(x.dtype)


def rope(x, positions, max_wavelength: float = 10_000.0):
    """Rotary position embedding on x[B, T, N, Dh] at integer positions[B, T]."""
    dh = x.shape[-1]
    freq = max_wavelength ** (-jnp.arange(0, dh // 2, dtype=jnp.float32) * 2.0 / dh)
    ang = positions.astype(jnp.float32)[..., None, None] * freq  # [B, T, 1, Dh/2]
    sin, cos = jnp.sin(ang), jnp.cos(ang)
    x1, x2 = jnp.split(x.astype(jnp.float32), 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)


def attention(q, k, v, mask, impl: str = "einsum"):
    """Grouped-query attention. q[B,T,Hq,Dh], k/v[B,S,Hkv,Dh], mask[B,T,S] bool -> [B,T,Hq,Dh].

    ``impl`` "einsum" is the plain softmax below; "xla" and "cudnn" go through
    ``jax.nn.dot_product_attention`` (cuDNN's fused kernel on a GPU, bf16/fp16 only).
    """
    if impl != "einsum":
        return jax.nn.dot_product_attention(q, k, v, mask=mask[:, None], implementation=impl)
    b, t, hq, dh = q.shape
    hkv = k.shape[2]
    qg = q.reshape(b, t, hkv, hq // hkv, dh)
    logits = jnp.einsum("btkgd,bskd->bkgts", qg, k, preferred_element_type=jnp.float32) / math.sqrt(dh)
    logits = jnp.where(mask[:, None, None, :, :], logits, _NEG)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    out = jnp.einsum("bkgts,bskd->btkgd", probs, v)
    return out.reshape(b, t, hq, dh)


def dense(p: dict, name: str, x, lora_scale: float = 1.0):
    """x @ W (+ lora_scale * x @ A @ B when the layer has LoRA factors).

    Paired LoRA factors (A [G, in, r], B [G, r, out], from ``pair_lora``) apply factor g to the
    g-th of G equal blocks of x's token axis x[B, G*T, in]: G LoRAs share one pass over W.
    """
    w = p[name]
    y = jnp.einsum("...i,io->...o", x, w.astype(x.dtype))
    if name + "_lora_a" in p:
        a = p[name + "_lora_a"].astype(x.dtype)
        bm = p[name + "_lora_b"].astype(x.dtype)
        if a.ndim == 3:
            g = a.shape[0]
            xg = x.reshape(x.shape[0], g, x.shape[1] // g, x.shape[2])
            lo = jnp.einsum("bgtr,gro->bgto", jnp.einsum("bgti,gir->bgtr", xg, a), bm)
            return y + lora_scale * lo.reshape(y.shape)
        y = y + lora_scale * jnp.einsum("...r,ro->...o", jnp.einsum("...i,ir->...r", x, a), bm)
    return y


def _block_diag(bs):
    """[L, r_i, o_i] blocks -> [L, sum r_i, sum o_i] with the blocks on the diagonal."""
    total = sum(b.shape[-1] for b in bs)
    rows, off = [], 0
    for b in bs:
        pad = [(0, 0)] * (b.ndim - 1) + [(off, total - off - b.shape[-1])]
        rows.append(jnp.pad(b, pad))
        off += b.shape[-1]
    return jnp.concatenate(rows, axis=-2)


FUSED = (("qkv", ("q", "k", "v")), ("gateup", ("gate", "up")))


def fuse_projections(p: dict) -> dict:
    """q/k/v -> one ``qkv`` and gate/up -> one ``gateup`` weight (and LoRA: A's side by side, B's
    block-diagonal, so x @ A_qkv @ B_qkv is exactly the three LoRA terms). Same function, fewer and
    larger matmuls; built once per forward or decode, outside the scans."""
    p = dict(p)
    for fused, parts in FUSED:
        if not all(n in p for n in parts):
            continue
        p[fused] = jnp.concatenate([p.pop(n) for n in parts], axis=-1)
        if parts[0] + "_lora_a" in p:
            p[fused + "_lora_a"] = jnp.concatenate([p.pop(n + "_lora_a") for n in parts], axis=-1)
            p[fused + "_lora_b"] = _block_diag([p.pop(n + "_lora_b") for n in parts])
    return p


def pair_lora(p: dict, other: dict) -> dict:
    """Stacked weights whose LoRA factors are [L, 2, ...]: this LoRA and ``other``'s (same names),
    for a forward whose token axis holds two blocks (see ``dense``)."""
    out = dict(p)
    for name, a in p.items():
        if name.endswith(("_lora_a", "_lora_b")):
            out[name] = jnp.stack([a, other[name].astype(a.dtype)], axis=1)
    return out


def sinusoidal_embedding(t, dim: int, min_period: float = 4e-3, max_period: float = 4.0):
    """Sine-cosine embedding of flow time t[B] in [0, 1] (openpi's periods)."""
    frac = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** frac
    ang = t.astype(jnp.float32)[:, None] / period[None, :] * 2 * jnp.pi
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)


def _normal(rngs, shape, std, dtype):
    return (std * jax.random.normal(rngs.params(), shape, jnp.float32)).astype(dtype)


class GemmaBlocks(nnx.Module):
    """``depth`` Gemma-style decoder layers (RMSNorm, GQA + RoPE, gated-GELU MLP), stacked.

    ``lora_rank > 0`` adds LoRA factors (A ~ N(0, 1/in), B = 0) to q, k, v, o,
    gate, up and down as ``nnx.LoRAParam`` so the trainable subspace is a filter.
    ``cond_dim > 0`` makes both norms adaptive (pi0.5's adaRMSNorm): a per-layer
    Dense of the flow-time embedding gives scale, shift and a residual gate.
    """

    def __init__(
        self,
        *,
        depth,
        width,
        mlp_dim,
        num_heads,
        num_kv_heads,
        head_dim,
        lora_rank=0,
        lora_alpha=1.0,
        cond_dim=0,
        param_dtype=jnp.float32,
        rngs: nnx.Rngs,
    ):
        self.depth, self.width, self.num_heads = depth, width, num_heads
        self.num_kv_heads, self.head_dim, self.cond_dim = num_kv_heads, head_dim, cond_dim
        self.lora_scale = float(lora_alpha) / max(lora_rank, 1)
        L, W, M = depth, width, mlp_dim
        shapes = {
            "q": (W, num_heads * head_dim),
            "k": (W, num_kv_heads * head_dim),
            "v": (W, num_kv_heads * head_dim),
            "o": (num_heads * head_dim, W),
            "gate": (W, M),
            "up": (W, M),
            "down": (M, W),
        }
        for name, (fi, fo) in shapes.items():
            setattr(self, name, nnx.Param(_normal(rngs, (L, fi, fo), 1.0 / math.sqrt(fi), param_dtype)))
            if lora_rank > 0:
                setattr(
                    self,
                    name + "_lora_a",
                    nnx.LoRAParam(_normal(rngs, (L, fi, lora_rank), 1.0 / math.sqrt(fi), jnp.float32)),
                )
                setattr(self, name + "_lora_b", nnx.LoRAParam(jnp.zeros((L, lora_rank, fo), jnp.float32)))
        self._names = tuple(shapes)
        self.attn_norm = nnx.Param(jnp.zeros((L, W), param_dtype))
        self.mlp_norm = nnx.Param(jnp.zeros((L, W), param_dtype))
        if cond_dim > 0:
            # Zero init: scale = shift = 0 and gate = 1 at the start, i.e. a plain block.
            self.mod_attn = nnx.Param(jnp.zeros((L, cond_dim, 3 * W), param_dtype))
            self.mod_mlp = nnx.Param(jnp.zeros((L, cond_dim, 3 * W), param_dtype))

    def stacked(self) -> dict:
        """The per-layer weights as a dict of [depth, ...] arrays (what scan slices)."""
        out = {}
        for name, var in vars(self).items():
            if isinstance(var, nnx.Variable):
                out[name] = var.value
        return out

    # One layer, split around attention so the caller decides what the queries see.
    def _modulation(self, p, which, cond):
        if self.cond_dim == 0:
            return None
        mod = jnp.einsum("bc,cw->bw", cond, p[which].astype(cond.dtype))
        scale, shift, gate = jnp.split(mod, 3, axis=-1)
        return scale[:, None], shift[:, None], 1.0 + gate[:, None]

    def _norm(self, p, which_norm, which_mod, x, cond):
        h = rms_norm(x, p[which_norm])
        mod = self._modulation(p, which_mod, cond)
        if mod is None:
            return h, 1.0
        scale, shift, gate = mod
        return h * (1.0 + scale) + shift, gate

    def pre_attention(self, p, x, positions, cond=None):
        """Returns (q, k, v, gate) with RoPE applied to q and k (p: ``stacked()`` sliced to one
        layer, plain or through ``fuse_projections``)."""
        b, t, _ = x.shape
        h, gate = self._norm(p, "attn_norm", "mod_attn", x, cond)
        s = self.lora_scale
        nq, nkv = self.num_heads * self.head_dim, self.num_kv_heads * self.head_dim
        if "qkv" in p:
            q, k, v = jnp.split(dense(p, "qkv", h, s), [nq, nq + nkv], axis=-1)
        else:
            q, k, v = dense(p, "q", h, s), dense(p, "k", h, s), dense(p, "v", h, s)
        q = q.reshape(b, t, self.num_heads, self.head_dim)
        k = k.reshape(b, t, self.num_kv_heads, self.head_dim)
        v = v.reshape(b, t, self.num_kv_heads, self.head_dim)
        return rope(q, positions), rope(k, positions), v, gate

    def post_attention(self, p, x, att, gate, cond=None):
        b, t = x.shape[:2]
        s = self.lora_scale
        x = x + gate * dense(p, "o", att.reshape(b, t, -1), s)
        h, gate_m = self._norm(p, "mlp_norm", "mod_mlp", x, cond)
        if "gateup" in p:
            g, u = jnp.split(dense(p, "gateup", h, s), 2, axis=-1)
        else:
            g, u = dense(p, "gate", h, s), dense(p, "up", h, s)
        y = jax.nn.gelu(g, approximate=True) * u
        return x + gate_m * dense(p, "down", y, s)


class ViTBlocks(nnx.Module):
    """``depth`` pre-LayerNorm ViT encoder layers (SigLIP-shaped), stacked."""

    def __init__(self, *, depth, width, mlp_dim, num_heads, param_dtype=jnp.float32, rngs: nnx.Rngs):
        self.num_heads = num_heads
        L, W, M = depth, width, mlp_dim
        for name, (fi, fo) in {"qkv": (W, 3 * W), "o": (W, W), "fc1": (W, M), "fc2": (M, W)}.items():
            setattr(self, name, nnx.Param(_normal(rngs, (L, fi, fo), 1.0 / math.sqrt(fi), param_dtype)))
            setattr(self, name + "_bias", nnx.Param(jnp.zeros((L, fo), param_dtype)))
        for name in ("ln1", "ln2"):
            setattr(self, name + "_scale", nnx.Param(jnp.ones((L, W), param_dtype)))
            setattr(self, name + "_bias", nnx.Param(jnp.zeros((L, W), param_dtype)))

    def __call__(self, x):
        p = {n: v.value for n, v in vars(self).items() if isinstance(v, nnx.Variable)}
        b, t, w = x.shape
        nh = self.num_heads
        full = jnp.ones((b, t, t), bool)

        def layer(x, lp):
            h = layer_norm(x, lp["ln1_scale"], lp["ln1_bias"])
            qkv = dense(lp, "qkv", h) + lp["qkv_bias"].astype(h.dtype)
            q, k, v = (a.reshape(b, t, nh, w // nh) for a in jnp.split(qkv, 3, axis=-1))
            x = x + dense(lp, "o", attention(q, k, v, full).reshape(b, t, w)) + lp["o_bias"].astype(h.dtype)
            h = layer_norm(x, lp["ln2_scale"], lp["ln2_bias"])
            h = jax.nn.gelu(dense(lp, "fc1", h) + lp["fc1_bias"].astype(h.dtype), approximate=True)
            return x + dense(lp, "fc2", h) + lp["fc2_bias"].astype(h.dtype), None

        x, _ = jax.lax.scan(layer, x, p)
        return x
