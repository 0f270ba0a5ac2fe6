"""Two learner processes on loopback (jax.distributed, 2 CPU devices each) vs one device: the
sharded cta_cycle over both gives the same parameters on the same global batch."""

import os
import socket
import subprocess
import sys


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_sharded_cta_cycle_matches_single_device():
    env = dict(os.environ, PYTHONPATH=os.getcwd(), JAX_NUM_CPU_DEVICES="2", JAX_PLATFORMS="cpu")
    port = _free_port()
    procs = [
        subprocess.Popen(
            [sys.executable, "tests/scripts/multihost_cta.py", str(port), str(i)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=900))
    finally:
        for p in procs:
            p.kill()
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0 and "OK" in out, out[-3000:] + err[-3000:]
