"""The online-RL stream: the context store K, episode commit and replay, sampling and retrieval,
the system modes, policy publication and swap, the actor and learner processes and their run directory;
Stage I and autonomous evaluation (stage1.py); the hil_serl baseline's SAC loop (hil_serl.py).

``from stream import ContextStore`` works; names are imported on first use (acob/lazy.py), so
``import stream.demos`` stays light. stream may import acob and envs, never experiments.
"""

from acob.lazy import lazy_face

_EXPORTS = {
    "context_store": ("ContextStore", "ContextStoreError", "UnknownIdError"),
    "codec": ("ContextCodec", "schema_mask"),
    "buffers": ("ExperienceLog", "ReplayBuffer", "commit_episode"),
    "access": ("Sampler", "Prefetcher", "AccessStats", "retrieve"),
    "modes": ("ModeSpec", "MODES", "get_mode"),
    "policy": ("PolicyTransport", "FileTransport", "PolicyPublisher", "PolicySubscriber"),
    "actor_loop": ("ActorConfig", "ActorCore", "ActorEnv", "run_actor"),
    "learner_loop": ("StreamConfig", "LockstepGate", "run_learner"),
    "layout": ("RunLayout",),
    "launch": ("ENV_FACTORIES", "Run", "init_run", "load_run", "actor_main", "learner_main", "spawn"),
    "demos": ("DemoWriter", "load_demos", "demo_meta"),
    "task_io": ("TaskIO", "model_overrides", "instruction_tokens", "task_env"),
    "stage1": ("train_stage1", "make_policy", "evaluate_policy", "demo_dataset"),
    "hil_serl": ("run_hil_serl",),
}

__getattr__, __dir__, __all__ = lazy_face(__name__, _EXPORTS)
