"""Which data and which loss terms make Stage II lose trials: a run's experience replayed offline, each
variant's policy then evaluated on the run's paired resets.

    python -m experiments.stage2_replay --run=runs/rsi --variants=bc_batch,bc_replay,full_batch,full_replay
    python -m experiments.stage2_replay --run=runs/rsi --variants=bc_demos,rel_only --actor_lr=1e-3

Each variant (stream/drift.py's VARIANTS: the objective's overrides, the batches' sampling and the
rows BC imitates) starts from the run's own Stage-II start, runs its critic warm-up and
``--cycles`` CTA cycles on the stored R and C, and is evaluated autonomously on the first
``--trials`` of the Stage-I evaluation's resets, paired with that evaluation. Writes
``<run>/replay_eval.json``; nothing else of the run is touched.
"""

import json
import os

import numpy as np
from absl import flags

from acob.atomic import atomic_write
from acob.metrics import mcnemar_p, paired_counts
from experiments import cli
from experiments.layout import TrainLayout
from experiments.logs import quiet_library_logs
from experiments.pipeline import evaluate_lora
from stream.drift import VARIANTS, replayed_policies

_RUN = flags.DEFINE_string("run", None, "Run directory of experiments.train.", required=True)
_CYCLES = flags.DEFINE_integer("cycles", 600, "CTA cycles after the critic's warm-up.", lower_bound=1)
_TRIALS = flags.DEFINE_integer(
    "trials", 20, "Autonomous trials per variant (the Stage-I evaluation's first).", lower_bound=1
)
_VARIANTS = flags.DEFINE_list(
    "variants", ["bc_batch", "bc_replay", "full_batch", "full_replay"], f"Variants, of {sorted(VARIANTS)}."
)
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the batches and the learner's noise.")
_ACTOR_LR = flags.DEFINE_float("actor_lr", None, "Every variant's LoRA learning rate (default: the run's).")


def main(argv):
    del argv
    quiet_library_logs()
    run = _RUN.value
    with open(TrainLayout(run).eval_stage1) as f:
        s1 = json.load(f)
    trials = min(_TRIALS.value, int(s1["trials"]))
    before = np.asarray(s1["success"][:trials], np.float64)
    out = {
        "run": run,
        "cycles": _CYCLES.value,
        "trials": trials,
        "seed": _SEED.value,
        "stage1_successes": int(before.sum()),
        "actor_lr": _ACTOR_LR.value,
    }
    for name, lora, m in replayed_policies(
        run, cycles=_CYCLES.value, variants=_VARIANTS.value, seed=_SEED.value, actor_lr=_ACTOR_LR.value
    ):
        ev = evaluate_lora(run, lora, trials, seed=s1.get("seed"))
        after = np.asarray(ev["success"], np.float64)
        gained, lost = paired_counts(before, after)
        out[name] = {
            "successes": int(after.sum()),
            "gained": gained,
            "lost": lost,
            "mcnemar_p": mcnemar_p(before, after),
            "failed_trials": np.flatnonzero(after == 0).tolist(),
            **{f"last_{k}": m[k] for k in ("bc_loss", "rel_loss", "ref_loss", "q_mean") if k in m},
        }
        print(
            f"{name:>16}: {int(after.sum())}/{trials} (Stage I {int(before.sum())}/{trials}; gained {gained}, "
            f"lost {lost})",
            flush=True,
        )
        atomic_write(os.path.join(run, "replay_eval.json"), json.dumps(out, indent=1).encode())


if __name__ == "__main__":
    cli.run(main)
