"""Alias of ``python -m stream.launch``: run the actor, the learner, or both on a run directory.

python -m experiments.actor_learner --run_dir=runs/x --role=both
"""

import sys

from stream.launch import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
