"""Serve a trained run's policy to openpi clients (openpi's websocket protocol, msgpack-numpy).

    python -m experiments.serve --run=runs/rsi_acob [--policy=stage1|latest] [--follow] \
        [--port=8000] [--host=127.0.0.1]

A client connects with ``openpi_client.websocket_client_policy.WebsocketClientPolicy(host,
port)`` and calls ``infer(obs)``: the reply's ``actions`` is the chunk in env units. The
observation keys, openpi's aliases and the error replies are in ``stream/serve.py``; the
server's metadata (sent on connect) lists them for the run. ``--follow`` swaps in each newly
published Stage-II LoRA while serving. An API key, if wanted, comes from the environment
variable VLA_SERVE_API_KEY or the file --api_key_file (never a flag: flags show in ``ps``).
"""

import os

from absl import flags

from experiments import cli
from experiments.logs import quiet_library_logs
from experiments.pipeline import POLICY_CHOICES, served_policy
from stream.serve import PolicyServer

_RUN = flags.DEFINE_string("run", None, "Run directory of experiments.train.", required=True)
_POLICY = flags.DEFINE_enum("policy", "latest", POLICY_CHOICES, "Stage I's policy or the latest Stage-II one.")
_FOLLOW = flags.DEFINE_bool("follow", False, "Swap in newly published Stage-II policies while serving.")
_HOST = flags.DEFINE_string("host", "127.0.0.1", "Address to bind (loopback unless given).")
_PORT = flags.DEFINE_integer("port", 8000, "Port (0: any free one).", lower_bound=0, upper_bound=65535)
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the flow noise for requests that carry none.")
_KEY_FILE = flags.DEFINE_string("api_key_file", None, "File holding the API key clients must send.")


def _api_key() -> str | None:
    if _KEY_FILE.value:
        with open(_KEY_FILE.value) as f:
            key = f.read().strip()
        if not key:
            raise ValueError(f"--api_key_file={_KEY_FILE.value} is empty")
        return key
    return os.environ.get("VLA_SERVE_API_KEY") or None


def main(argv):
    del argv
    quiet_library_logs()
    policy = served_policy(_RUN.value, _POLICY.value, follow=_FOLLOW.value, seed=_SEED.value)
    PolicyServer(policy, _HOST.value, _PORT.value, api_key=_api_key(), log_fn=print).serve_forever()


if __name__ == "__main__":
    cli.run(main)
