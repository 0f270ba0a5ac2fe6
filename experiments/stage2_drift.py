"""How far each ingredient of the Stage-II objective moves a run's policy from its Stage I (offline replay).

    python -m experiments.stage2_drift --run=runs/rsi
    python -m experiments.stage2_drift --run=runs/rsi --cycles=300 --variants=bc,full

Replays the run's stored R and C through the learner once per variant (stream/drift.py) and
prints the drift table; writes it to ``<run>/drift.json``.
"""

import json
import os

from absl import flags

from acob.atomic import atomic_write
from experiments import cli
from experiments.logs import quiet_library_logs
from stream.drift import VARIANTS, drift_table

_RUN = flags.DEFINE_string("run", None, "Run directory (experiments.train --out, or its stream/).", required=True)
_CYCLES = flags.DEFINE_integer("cycles", 600, "CTA cycles after the critic's warm-up.", lower_bound=1)
_STATES = flags.DEFINE_integer(
    "states", 256, "Demonstration and online states the drift is measured at.", lower_bound=1
)
_VARIANTS = flags.DEFINE_list("variants", list(VARIANTS), f"Rows to run, of {sorted(VARIANTS)}.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the batches, probe states and noise.")


def markdown(table: dict) -> str:
    def fmt(v):
        return "-" if v is None else f"{v:.4f}"

    rows = [
        "| variant | drift demo / online | arm demo / online | gripper demo / online "
        "| arm step demo / online (Stage I's) |",
        "|---|---|---|---|---|",
    ]
    for name, r in table.items():
        if name == "setup":
            continue
        rows.append(
            f"| {name} | {fmt(r['drift_demo'])} / {fmt(r['drift_online'])} | {fmt(r['arm_demo'])} / "
            f"{fmt(r['arm_online'])} | {fmt(r['gripper_demo'])} / {fmt(r['gripper_online'])} | "
            f"{fmt(r.get('arm_step_demo'))} / {fmt(r.get('arm_step_online'))} "
            f"({fmt(r.get('arm_step_ref_demo'))} / {fmt(r.get('arm_step_ref_online'))}) |"
        )
    return "\n".join(rows)


def main(argv):
    del argv
    quiet_library_logs()
    table = drift_table(
        _RUN.value, cycles=_CYCLES.value, states=_STATES.value, variants=_VARIANTS.value, seed=_SEED.value
    )
    atomic_write(os.path.join(_RUN.value, "drift.json"), json.dumps(table, indent=1).encode())
    print(markdown(table))


if __name__ == "__main__":
    cli.run(main)
