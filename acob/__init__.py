"""ACoB: the model (pi0.5-style VLA with a cached prefix, LoRA), the losses (Eqs. 6-15), the critic
ensemble, the learner updates, and the small pieces the other packages build on.

The lowest layer: acob imports nothing of stream, envs, robots or experiments. The names below
are imported on first use (acob/lazy.py), so ``import acob.atomic`` does not load jax.
"""

from acob.lazy import lazy_face

_EXPORTS = {
    "atomic": ("atomic_write", "atomic_open", "fsync_dir"),
    "config": ("ModelConfig", "ACoBConfig", "PRESETS", "get_preset"),
    "losses": (
        "td_target",
        "td_loss",
        "correction_flags",
        "rank_loss",
        "critic_loss",
        "relative_advantage",
        "relative_loss",
        "behavior_mask",
        "flow_matching_bc_loss",
        "reference_loss",
        "actor_loss",
    ),
    "learner": ("Learner", "make_learner"),
    "policy": ("PolicyOutput", "encode", "sample", "act", "jit_policy"),
    "types": ("Context", "Observation", "Transition", "ILBatch"),
    "vla": ("PrefixEncoder", "ActionExpert", "VLA", "sample_actions"),
    "state": ("Graphs", "ILState", "ACoBState", "init_il", "init_acob", "merge_vla", "merge_expert"),
    "critic": ("CriticEnsemble", "CriticOutput", "critic_action_repr", "correction_flags_of"),
    "lora": ("split_trainable", "to_pure", "from_pure"),
    "tokenizer": ("ByteTokenizer",),
    "normalize": ("NormStats", "compute_stats", "save_stats", "load_stats"),
    "metrics": ("wilson_interval", "episode_metrics"),
    "sharding": ("make_mesh", "shard_batch"),
}

__getattr__, __dir__, __all__ = lazy_face(__name__, _EXPORTS)
