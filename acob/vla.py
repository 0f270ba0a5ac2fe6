"""A pi0.5-style flow-matching VLA: prefix encoder F, action expert G, LoRA on G.

    z_t = F(o_t, l, q_t)         the per-layer prefix key/value cache + mask (the context)
    v   = G(x_eta, z_t, eta)     the flow velocity over H action tokens
    a_t = Euler(G, z_t, eps)     eta = 1 (noise) -> 0 (action), differentiable (scan)

Attention follows pi0: prefix tokens attend bidirectionally among themselves
and never see action tokens; action tokens see the prefix and each other. So
the prefix cache stays valid while only the expert (or its LoRA) changes, and
the learner can train the expert from stored contexts without prefix weights.

Observations are ``acob.types.Observation``: always ``tokens`` int[B, Lt],
``token_mask`` bool[B, Lt] and ``state`` float[B, S] in [-1, 1]; then either
``images`` float[B, C, H, W, 3] in [-1, 1] with ``image_mask`` bool[B, C] (pixel
runs), or ``privileged`` float[B, P] (fast simulation runs). Both give the same
Context interface.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float

from acob.config import ModelConfig
from acob.layers import (
    GemmaBlocks,
    ViTBlocks,
    attention,
    fuse_projections,
    layer_norm,
    pair_lora,
    rms_norm,
    sinusoidal_embedding,
)
from acob.types import Context, Observation

__all__ = [
    "Context",
    "PrefixEncoder",
    "ActionExpert",
    "VLA",
    "sample_actions",
    "sample_actions_pair",
    "joint_velocity",
    "sample_flow_time",
]


def _dtype(name):
    return jnp.dtype(name)


def _check_obs(cfg: ModelConfig, obs: Observation) -> None:
    if not isinstance(obs, Observation):
        raise TypeError(f"observations are acob.types.Observation, got {type(obs).__name__}")
    if obs.uses_images == (obs.privileged is not None):
        raise ValueError("observation needs exactly one of 'images' (with 'image_mask') or 'privileged'")
    if obs.state.shape[-1] != cfg.state_dim:
        raise ValueError(f"obs.state has {obs.state.shape[-1]} dims, config expects {cfg.state_dim}")
    if obs.tokens.shape[-1] != cfg.max_text_tokens:
        raise ValueError(f"obs.tokens has length {obs.tokens.shape[-1]}, config expects {cfg.max_text_tokens}")
    if obs.uses_images:
        want = (cfg.num_cameras, cfg.image_size, cfg.image_size, 3)
        if tuple(obs.images.shape[1:]) != want:
            raise ValueError(f"obs.images must be [B, {', '.join(map(str, want))}], got {obs.images.shape}")
        if obs.image_mask is None:
            raise ValueError("observation with 'images' is missing 'image_mask'")
    elif obs.privileged.shape[-1] != cfg.privileged_dim:
        raise ValueError(f"obs.privileged has {obs.privileged.shape[-1]} dims, config expects {cfg.privileged_dim}")


class PrefixEncoder(nnx.Module):
    """F: vision tower (or privileged tokens) + instruction + discretised state -> KV cache."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        pd = _dtype(cfg.param_dtype)
        pp = cfg.patch_size * cfg.patch_size * 3

        def std(fan_in):
            return 1.0 / fan_in**0.5

        def n(shape, s):
            return nnx.Param((s * jax.random.normal(rngs.params(), shape)).astype(pd))

        # Vision tower (SigLIP-shaped) + projector into the prefix width.
        self.patch_embed = n((pp, cfg.vision_width), std(pp))
        self.patch_bias = nnx.Param(jnp.zeros((cfg.vision_width,), pd))
        self.vision_pos = n((cfg.tokens_per_image, cfg.vision_width), 0.02)
        self.vision = ViTBlocks(
            depth=cfg.vision_depth,
            width=cfg.vision_width,
            mlp_dim=cfg.vision_mlp_dim,
            num_heads=cfg.vision_heads,
            param_dtype=pd,
            rngs=rngs,
        )
        self.vision_ln_scale = nnx.Param(jnp.ones((cfg.vision_width,), pd))
        self.vision_ln_bias = nnx.Param(jnp.zeros((cfg.vision_width,), pd))
        self.vision_proj = n((cfg.vision_width, cfg.width), std(cfg.vision_width))
        # Privileged features -> tokens, behind the same interface as image patches.
        self.priv_proj = n((cfg.privileged_dim, cfg.num_privileged_tokens * cfg.width), std(cfg.privileged_dim))
        # Token embeddings (instruction; discretised state, one learned offset per state dim).
        self.text_embed = n((cfg.vocab_size, cfg.width), 1.0)
        if cfg.variant == "pi05":  # pi0 reads the state in the expert's suffix instead
            self.state_embed = n((cfg.state_bins, cfg.width), 1.0)
            self.state_dim_embed = n((cfg.state_dim, cfg.width), 0.02)
        self.blocks = GemmaBlocks(
            depth=cfg.depth,
            width=cfg.width,
            mlp_dim=cfg.mlp_dim,
            num_heads=cfg.num_heads,
            num_kv_heads=cfg.num_kv_heads,
            head_dim=cfg.head_dim,
            param_dtype=pd,
            rngs=rngs,
        )

    # --- token formation -------------------------------------------------
    def vision_features(self, images):
        """images[B, C, H, W, 3] -> per-camera patch embeddings [B, C, Np, Wv]."""
        cfg = self.cfg
        b, c, hgt, wid, _ = images.shape
        p = cfg.patch_size
        x = images.astype(_dtype(cfg.dtype)).reshape(b * c, hgt // p, p, wid // p, p, 3)
        x = x.transpose(0, 1, 3, 2, 4, 5).reshape(b * c, (hgt // p) * (wid // p), p * p * 3)
        x = x @ self.patch_embed.value.astype(x.dtype) + self.patch_bias.value.astype(x.dtype)
        x = x + self.vision_pos.value.astype(x.dtype)[None]
        x = self.vision(x)
        x = layer_norm(x, self.vision_ln_scale.value, self.vision_ln_bias.value)
        return x.reshape(b, c, -1, cfg.vision_width)

    def embed(self, obs: Observation):
        """Prefix tokens [B, T, W], their mask [B, T], and the critic's frozen visual features."""
        cfg = self.cfg
        _check_obs(cfg, obs)
        dt = _dtype(cfg.dtype)
        b = obs.batch_size
        if obs.uses_images:
            feats = self.vision_features(obs.images)  # [B, C, Np, Wv]
            cam_mask = jnp.asarray(obs.image_mask, bool)
            obs_tok = (feats @ self.vision_proj.value.astype(dt)).reshape(b, -1, cfg.width)
            obs_mask = jnp.repeat(cam_mask, cfg.tokens_per_image, axis=1)
            pooled = jnp.where(cam_mask[:, :, None], jnp.mean(feats, axis=2), 0.0)
            critic_feat = pooled.reshape(b, -1).astype(jnp.float32)
        else:
            priv = obs.privileged.astype(dt)
            obs_tok = (priv @ self.priv_proj.value.astype(dt)).reshape(b, cfg.num_privileged_tokens, cfg.width)
            obs_mask = jnp.ones((b, cfg.num_privileged_tokens), bool)
            critic_feat = obs.privileged.astype(jnp.float32)
        text = jnp.take(self.text_embed.value, obs.tokens, axis=0).astype(dt)
        parts, masks = [obs_tok.astype(dt), text], [obs_mask, jnp.asarray(obs.token_mask, bool)]
        if cfg.variant == "pi05":
            # pi0.5 discretises the state into 256 bins so the prefix depends on proprioception.
            bins = jnp.clip(((obs.state + 1.0) * 0.5 * cfg.state_bins).astype(jnp.int32), 0, cfg.state_bins - 1)
            parts.append((jnp.take(self.state_embed.value, bins, axis=0) + self.state_dim_embed.value[None]).astype(dt))
            masks.append(jnp.ones(bins.shape, bool))
        tokens = jnp.concatenate(parts, axis=1) * jnp.sqrt(cfg.width).astype(dt)
        return tokens, jnp.concatenate(masks, axis=1), critic_feat

    # --- the cache --------------------------------------------------------
    def encode(self, obs: Observation) -> tuple[Context, Float[Array, "B F"]]:
        """z_t = F(o_t, l, q_t): runs the prefix once and keeps every layer's k and v."""
        x, mask, feat = self.embed(obs)
        positions = jnp.cumsum(mask, axis=1) - 1
        attn_mask = mask[:, None, :] & mask[:, :, None] | jnp.eye(mask.shape[1], dtype=bool)[None]
        blocks = self.blocks
        impl = self.cfg.attention_impl
        params = fuse_projections(blocks.stacked()) if self.cfg.fuse_projections else blocks.stacked()

        def layer(x, lp):
            q, k, v, gate = blocks.pre_attention(lp, x, positions)
            x = blocks.post_attention(lp, x, attention(q, k, v, attn_mask, impl), gate)
            return x, (k, v)

        _, (ks, vs) = jax.lax.scan(layer, x, params)
        state = obs.state.astype(jnp.float32) if self.cfg.variant == "pi0" else None
        return Context(k=ks, v=vs, mask=mask, state=state), feat


class ActionExpert(nnx.Module):
    """G: a transformer over the H action tokens, time-conditioned by adaRMSNorm, with LoRA.

    Variant "pi0": the suffix is [state token, H action tokens] per chunk (the state token sees
    the prefix and itself, the action tokens also see it), flow time is concatenated to each
    action token and mixed by a two-layer MLP, and the norms are plain RMSNorm.
    """

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs, lora: bool = True):
        self.cfg = cfg
        pd = _dtype(cfg.param_dtype)
        we = cfg.expert_width

        def n(shape, s):
            return nnx.Param((s * jax.random.normal(rngs.params(), shape)).astype(pd))

        self.action_in = n((cfg.action_dim, we), 1.0 / cfg.action_dim**0.5)
        self.action_in_bias = nnx.Param(jnp.zeros((we,), pd))
        pi0 = cfg.variant == "pi0"
        if pi0:
            self.state_proj = n((cfg.state_dim, we), 1.0 / cfg.state_dim**0.5)
            self.state_proj_bias = nnx.Param(jnp.zeros((we,), pd))
            self.action_time_mlp_in = n((2 * we, we), 1.0 / (2 * we) ** 0.5)
            self.action_time_mlp_in_bias = nnx.Param(jnp.zeros((we,), pd))
            self.action_time_mlp_out = n((we, we), 1.0 / we**0.5)
            self.action_time_mlp_out_bias = nnx.Param(jnp.zeros((we,), pd))
        else:
            self.time_mlp_1 = n((we, we), 1.0 / we**0.5)
            self.time_mlp_2 = n((we, we), 1.0 / we**0.5)
        self.blocks = GemmaBlocks(
            depth=cfg.depth,
            width=we,
            mlp_dim=cfg.expert_mlp_dim,
            num_heads=cfg.num_heads,
            num_kv_heads=cfg.num_kv_heads,
            head_dim=cfg.head_dim,
            lora_rank=cfg.lora_rank if lora else 0,
            lora_alpha=cfg.lora_alpha,
            cond_dim=0 if pi0 else we,
            param_dtype=pd,
            rngs=rngs,
        )
        self.final_norm = nnx.Param(jnp.zeros((we,), pd))
        if not pi0:
            self.final_mod = nnx.Param(jnp.zeros((we, 2 * we), pd))
        self.action_out = n((we, cfg.action_dim), 1.0 / we**0.5)
        self.action_out_bias = nnx.Param(jnp.zeros((cfg.action_dim,), pd))

    @property
    def suffix_len(self) -> int:
        """Suffix tokens per chunk: H action tokens, after a state token in the pi0 variant."""
        return self.cfg.horizon + (self.cfg.variant == "pi0")

    def embed(self, x_eta, eta, group: int = 1, state=None):
        """Suffix tokens [B, group*suffix_len, We] and the time condition [B, We] (None for pi0,
        whose tokens carry the time themselves and which needs ``state`` [B, S])."""
        cfg = self.cfg
        dt = _dtype(cfg.dtype)
        if x_eta.shape[1:] != (group * cfg.horizon, cfg.action_dim):
            raise ValueError(f"x_eta must be [B, {group * cfg.horizon}, {cfg.action_dim}], got {x_eta.shape}")
        tok = x_eta.astype(dt) @ self.action_in.value.astype(dt) + self.action_in_bias.value.astype(dt)
        temb = sinusoidal_embedding(jnp.broadcast_to(eta, x_eta.shape[:1]), cfg.expert_width).astype(dt)
        if cfg.variant == "pi05":
            cond = jax.nn.swish(temb @ self.time_mlp_1.value.astype(dt))
            cond = jax.nn.swish(cond @ self.time_mlp_2.value.astype(dt))
            return tok, cond
        if state is None:
            raise ValueError("the pi0 variant's expert needs the state (Context.state, set by its prefix)")
        b, we = tok.shape[0], cfg.expert_width
        at = jnp.concatenate([tok, jnp.broadcast_to(temb[:, None], tok.shape)], axis=-1)
        at = jax.nn.swish(at @ self.action_time_mlp_in.value.astype(dt) + self.action_time_mlp_in_bias.value.astype(dt))
        at = at @ self.action_time_mlp_out.value.astype(dt) + self.action_time_mlp_out_bias.value.astype(dt)
        st = state.astype(dt) @ self.state_proj.value.astype(dt) + self.state_proj_bias.value.astype(dt)
        st = jnp.broadcast_to(st[:, None, None], (b, group, 1, we))
        return jnp.concatenate([st, at.reshape(b, group, cfg.horizon, we)], axis=2).reshape(b, -1, we), None

    def suffix_mask(self, group: int = 1):
        """[group*suffix_len]^2: which suffix token sees which. Each chunk sees only its own block;
        in pi0 a block's state token (its first) does not see the block's action tokens."""
        n = self.suffix_len
        i = jnp.arange(group * n)
        own = (i[:, None] // n) == (i[None, :] // n)
        if self.cfg.variant == "pi0":
            own = own & ((i[None, :] % n == 0) | (i[:, None] % n > 0))
        return own

    def head(self, x, cond):
        """Velocities [B, group*H, D] from the suffix's last hidden states (state tokens dropped)."""
        cfg = self.cfg
        if cfg.variant == "pi0":
            b, t, we = x.shape
            x = x.reshape(b, t // self.suffix_len, self.suffix_len, we)[:, :, 1:].reshape(b, -1, we)
        h = rms_norm(x, self.final_norm.value)
        if cond is not None:
            scale, shift = jnp.split(cond @ self.final_mod.value.astype(cond.dtype), 2, axis=-1)
            h = h * (1.0 + scale[:, None]) + shift[:, None]
        out = h @ self.action_out.value.astype(h.dtype) + self.action_out_bias.value.astype(h.dtype)
        return out.astype(jnp.float32)

    def decode_params(self, other_lora: dict | None = None) -> dict:
        """The stacked layer weights as every step of a decode reads them, built once per decode:
        q/k/v and gate/up fused (``cfg.fuse_projections``) and, with ``other_lora`` (another LoRA's
        stacked factors), each LoRA factor paired with it for a two-block decode (``layers.dense``)."""
        p = self.blocks.stacked()
        if other_lora is not None:
            p = pair_lora(p, other_lora)
        return fuse_projections(p) if self.cfg.fuse_projections else p

    def __call__(self, ctx: Context, x_eta, eta, params: dict | None = None, group: int = 1) -> Float[Array, "B H D"]:
        """v(x_eta, z, eta) from the cached prefix.

        ``group`` > 1: x_eta holds ``group`` chunks per sample [B, group*H, D], each seeing the
        prefix and only its own tokens, with the LoRA of its block (``params`` from
        ``decode_params(other_lora)``): several policies decoded in one pass.
        """
        cfg = self.cfg
        x, cond = self.embed(x_eta, eta, group, ctx.state)
        b, gh = x.shape[:2]
        if ctx.k.shape[1] != b:
            raise ValueError(f"context batch {ctx.k.shape[1]} does not match action batch {b}")
        # Suffix tokens continue the prefix's RoPE positions after its valid tokens.
        positions = ctx.positions_used[:, None] + jnp.tile(jnp.arange(self.suffix_len), group)[None, :]
        own = self.suffix_mask(group)
        suffix_mask = jnp.concatenate(
            [
                jnp.broadcast_to(ctx.mask[:, None, :], (b, gh, ctx.mask.shape[1])),
                jnp.broadcast_to(own[None], (b, gh, gh)),
            ],
            axis=-1,
        )
        blocks = self.blocks
        impl = cfg.attention_impl

        def layer(x, inputs):
            lp, pk, pv = inputs
            q, k, v, gate = blocks.pre_attention(lp, x, positions, cond)
            kk = jnp.concatenate([pk.astype(k.dtype), k], axis=1)
            vv = jnp.concatenate([pv.astype(v.dtype), v], axis=1)
            return blocks.post_attention(lp, x, attention(q, kk, vv, suffix_mask, impl), gate, cond), None

        if cfg.remat:
            layer = jax.checkpoint(layer, policy=jax.checkpoint_policies.nothing_saveable)
        params = self.decode_params() if params is None else params
        x, _ = jax.lax.scan(layer, x, (params, ctx.k, ctx.v), unroll=cfg.layer_unroll)
        return self.head(x, cond)


class VLA(nnx.Module):
    """The whole policy: ``prefix`` (frozen in Stage II) and ``expert`` (base + LoRA)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.prefix = PrefixEncoder(cfg, rngs=rngs)
        self.expert = ActionExpert(cfg, rngs=rngs)

    def encode_prefix(self, obs):
        return self.prefix.encode(obs)

    def sample_actions(self, ctx: Context, noise, num_steps: int | None = None):
        return sample_actions(self.expert, ctx, noise, num_steps or self.cfg.num_sample_steps)


def _euler(expert: ActionExpert, ctx: Context, x0, num_steps: int, params: dict, group: int):
    dt = -1.0 / num_steps

    def step(x, i):
        eta = 1.0 - i.astype(jnp.float32) / num_steps
        return x + dt * expert(ctx, x, eta, params, group), None

    x, _ = jax.lax.scan(step, x0.astype(jnp.float32), jnp.arange(num_steps), unroll=expert.cfg.decode_unroll)
    return x


def sample_actions(expert: ActionExpert, ctx: Context, noise: Float[Array, "B H D"], num_steps: int):
    """Euler integration of dx/deta = v from eta = 1 (noise) to 0 (action) in ``num_steps``.

    A ``scan`` (not openpi's ``while_loop``), so reverse-mode gradients flow
    through every step, as the relative-advantage loss needs. The layer weights
    are prepared once (``decode_params``) and shared by every step.
    """
    return _euler(expert, ctx, noise, num_steps, expert.decode_params(), 1)


def sample_actions_pair(
    expert: ActionExpert, other_lora: dict, ctx: Context, noise: Float[Array, "B H D"], num_steps: int
):
    """(expert's chunk, the chunk of the same base with ``other_lora``), both from ``noise``: one
    decode over 2H tokens per sample, each chunk seeing the prefix and itself only, so each equals
    its own ``sample_actions`` (tests hold them together) while the weights and the cached prefix
    are read once for both."""
    h = noise.shape[1]
    x = _euler(expert, ctx, jnp.concatenate([noise, noise], axis=1), num_steps, expert.decode_params(other_lora), 2)
    return x[:, :h], x[:, h:]


def joint_velocity(prefix: PrefixEncoder, expert: ActionExpert, obs: Observation, x_eta, eta):
    """Reference path: one uncached joint forward of prefix and action tokens.

    Both streams go through every layer together, in one attention over the
    concatenated sequence with pi0's block mask. It must agree with
    ``expert(prefix.encode(obs)[0], x_eta, eta)``; tests hold the two together.
    """
    xp, pmask, _ = prefix.embed(obs)
    xs, cond = expert.embed(x_eta, eta, 1, obs.state if expert.cfg.variant == "pi0" else None)
    b, t = pmask.shape
    h = xs.shape[1]
    pos_p = jnp.cumsum(pmask, axis=1) - 1
    pos_s = jnp.sum(pmask, axis=1, keepdims=True) + jnp.arange(h)[None]
    valid = jnp.concatenate([pmask, jnp.ones((b, h), bool)], axis=1)
    is_prefix = jnp.arange(t + h) < t
    # Row i may see column j if j is valid and (j is prefix, or i and j are suffix tokens that
    # the expert's own suffix mask lets i see).
    suffix = jnp.zeros((t + h, t + h), bool).at[t:, t:].set(expert.suffix_mask(1))
    mask = valid[:, None, :] & (is_prefix[None, None, :] | suffix[None])
    mask = mask | jnp.eye(t + h, dtype=bool)[None]
    pb, eb = prefix.blocks, expert.blocks

    def layer(carry, lps):
        xp, xs = carry
        lpp, lpe = lps
        qp, kp, vp, gp = pb.pre_attention(lpp, xp, pos_p)
        qs, ks, vs, gs = eb.pre_attention(lpe, xs, pos_s, cond)

        def cat(a, c):
            return jnp.concatenate([a, c.astype(a.dtype)], axis=1)

        out = attention(cat(qp, qs), cat(kp, ks), cat(vp, vs), mask)
        xp = pb.post_attention(lpp, xp, out[:, :t], gp)
        xs = eb.post_attention(lpe, xs, out[:, t:], gs, cond)
        return (xp, xs), None

    (_, xs), _ = jax.lax.scan(layer, (xp, xs), (pb.stacked(), eb.stacked()))
    return expert.head(xs, cond)


def sample_flow_time(rng, batch: int):
    """eta ~ Beta(1.5, 1) * 0.999 + 0.001 (openpi's schedule; more weight near noise)."""
    return jax.random.beta(rng, 1.5, 1.0, (batch,)) * 0.999 + 0.001
