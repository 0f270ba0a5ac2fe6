"""Parameter counts per component, from shapes only (jax.eval_shape: nothing is allocated)."""

from __future__ import annotations

from flax import nnx

from acob.config import ModelConfig
from acob.critic import CriticEnsemble
from acob.lora import num_params, split_trainable
from acob.state import critic_feature_dim
from acob.vla import VLA

__all__ = ["param_counts"]


def param_counts(cfg: ModelConfig, *, use_images: bool = True) -> dict[str, int]:
    """Counts for ``vision`` (tower + projector), ``prefix_llm`` (transformer blocks, no token
    embeddings), ``action_expert`` (without LoRA), ``lora`` and ``critic`` (all K critics)."""
    vla = nnx.eval_shape(lambda: VLA(cfg, rngs=nnx.Rngs(0)))
    critic = nnx.eval_shape(lambda: CriticEnsemble(cfg, critic_feature_dim(cfg, use_images), rngs=nnx.Rngs(0)))
    _, lora, expert = split_trainable(vla.expert)
    p = vla.prefix
    vision = num_params(nnx.state(p.vision)) + sum(
        num_params(getattr(p, n).value)
        for n in ("patch_embed", "patch_bias", "vision_pos", "vision_ln_scale", "vision_ln_bias", "vision_proj")
    )
    embeddings = sum(
        num_params(getattr(p, n).value) for n in ("text_embed", "state_embed", "state_dim_embed", "priv_proj")
    )
    return {
        "vision": vision,
        "prefix_llm": num_params(nnx.state(p.blocks)),
        "prefix_embeddings": embeddings,
        "action_expert": num_params(expert),
        "lora": num_params(lora),
        "critic": num_params(nnx.state(critic)),
    }
