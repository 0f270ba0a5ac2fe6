"""Stage I + Stage II of ACoB on the synthetic precision problem (acob.synthetic); prints what it learned.

python -m experiments.learner_demo --preset=tiny --cycles=400
"""

import json

from absl import flags

from acob.synthetic import SyntheticConfig, run
from experiments import cli

_PRESET = flags.DEFINE_string("preset", "tiny", "Model preset.")
_CYCLES = flags.DEFINE_integer("cycles", SyntheticConfig.cycles, "Stage-II CTA cycles.")
_IL_STEPS = flags.DEFINE_integer("il_steps", SyntheticConfig.il_steps, "Stage-I imitation steps.")
_SEED = flags.DEFINE_integer("seed", 0, "Random seed.")


def main(argv):
    del argv
    out = run(SyntheticConfig(preset=_PRESET.value, cycles=_CYCLES.value, il_steps=_IL_STEPS.value, seed=_SEED.value))
    print()
    print(f"{'':24s}{'Stage I':>10s}{'Stage II':>10s}")
    print(f"{'success (within tol.)':24s}{out['stage1_success']:>10.2f}{out['stage2_success']:>10.2f}")
    print(f"{'mean max |a - a*|':24s}{out['stage1_max_error']:>10.3f}{out['stage2_max_error']:>10.3f}")
    print(f"interventions: {out['interventions']} of {out['decisions']} online decisions")
    print(json.dumps(out))


if __name__ == "__main__":
    cli.run(main)
