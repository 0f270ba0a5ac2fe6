"""Learner throughput per system mode, side by side on this machine; one JSON line per mode.

python -m experiments.bench_stream --preset=small --modes=acob_stream,no_kv_cache --minutes=1 --out=bench.jsonl
"""

import json
import sys

from absl import flags

from experiments import cli
from stream.bench import bench_modes
from stream.modes import MODES

_PRESET = flags.DEFINE_string("preset", "small", "Model preset.")
_MODES = flags.DEFINE_list("modes", list(MODES), "Comma-separated system modes.")
_MINUTES = flags.DEFINE_float("minutes", 1.0, "Learner wall time per mode.")
_BATCH = flags.DEFINE_integer("batch", 32, "Learner batch B.")
_EPISODES = flags.DEFINE_integer("episodes", 32, "Synthetic episodes to fill the store with.")
_STEPS = flags.DEFINE_integer("steps", 32, "Decisions per synthetic episode.")
_IMAGES = flags.DEFINE_bool("images", False, "Use image observations (vision tower in the prefix).")
_RUN_DIR = flags.DEFINE_string("run_dir", None, "Keep the filled run here (default: a temporary dir).")
_OUT = flags.DEFINE_string("out", None, "Also write the JSON lines here (notebooks/stream_benchmark.ipynb reads them).")

KEYS = (
    "mode",
    "cta_cycles",
    "cta_per_s",
    "latency_mean_s",
    "latency_median_s",
    "learner_wait_fraction",
    "bytes_read",
    "bytes_read_per_cycle",
    "host_peak_rss_bytes",
)


def main(argv):
    del argv
    for m in _MODES.value:
        if m not in MODES:
            sys.exit(f"unknown mode {m!r}; choose from {sorted(MODES)}")
    results = bench_modes(
        _PRESET.value,
        _MODES.value,
        minutes=_MINUTES.value,
        batch=_BATCH.value,
        episodes=_EPISODES.value,
        steps=_STEPS.value,
        use_images=_IMAGES.value,
        run_dir=_RUN_DIR.value,
        log=lambda s: print(s, file=sys.stderr, flush=True),
    )
    lines = [json.dumps({**{k: r[k] for k in KEYS}, **{k: v for k, v in r.items() if k not in KEYS}}) for r in results]
    for line in lines:
        print(line, flush=True)
    if _OUT.value:
        with open(_OUT.value, "w") as f:
            f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    cli.run(main)
