"""Sharded (4 CPU devices) vs single-device learner: same parameters on the same global batch."""

import os
import subprocess
import sys


def test_sharded_cta_cycle_matches_single_device():
    env = dict(os.environ, PYTHONPATH=os.getcwd(), JAX_NUM_CPU_DEVICES="4", JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "tests/scripts/sharded_cta.py"], env=env, capture_output=True, text=True, timeout=900
    )
    assert out.returncode == 0 and "OK" in out.stdout, out.stdout[-3000:] + out.stderr[-3000:]
