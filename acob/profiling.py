"""Where a jitted call's time goes: a ``jax.profiler`` trace summarised into its top kernels.

    summary = profile_calls(lambda: step(), iters=3)
    summary["busy_fraction"], summary["top"][0]      # {"name", "ms_per_call", "share", "calls_per_call"}

The trace is the Perfetto JSON that ``jax.profiler.trace(create_perfetto_trace=True)`` writes.
On a GPU the kernels are the events of the ``/device:GPU:N`` processes; on the CPU, the XLA
thunk events of the host's XLA threads. ``busy_fraction`` is the union of kernel intervals over
the wall time of the traced calls: far below 1 means the device waits on launches and loops.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re
import tempfile
import time
from collections.abc import Callable

import jax

__all__ = ["profile_calls", "summarize_trace", "kernel_category"]

_CATEGORIES = (
    ("attention", re.compile(r"flash|fmha|cudnn|attention|softmax", re.I)),
    ("matmul", re.compile(r"gemm|cutlass|xmma|nvjet|matmul|dot|cublas|wgmma", re.I)),
    ("copy", re.compile(r"memcpy|memset|copy|transpose|dynamic[-_]update[-_]slice|dynamic[-_]slice|concat", re.I)),
    ("reduction", re.compile(r"reduce|scatter", re.I)),
    ("fusion", re.compile(r"fusion|loop_|input_|kernel", re.I)),
)


def kernel_category(name: str) -> str:
    """A coarse class of a kernel name: attention, matmul, copy, reduction, fusion or other."""
    for cat, pat in _CATEGORIES:
        if pat.search(name):
            return cat
    return "other"


def _union_us(intervals) -> float:
    total, end = 0.0, None
    for s, e in sorted(intervals):
        if end is None or s > end:
            total += e - s
            end = e
        elif e > end:
            total += e - end
            end = e
    return total


def summarize_trace(path: str, *, calls: int, wall_s: float, top: int = 15) -> dict:
    """Kernel totals of a Perfetto trace of ``calls`` calls that took ``wall_s`` seconds."""
    with gzip.open(path, "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    procs, threads = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            procs[e["pid"]] = e["args"]["name"]
        elif e.get("ph") == "M" and e.get("name") == "thread_name":
            threads[(e["pid"], e.get("tid"))] = e["args"]["name"]
    device_pids = {p for p, n in procs.items() if n.startswith("/device:")}

    def is_kernel(e) -> bool:
        if e.get("ph") != "X" or e.get("dur") is None:
            return False
        if device_pids:
            return e["pid"] in device_pids
        thread = threads.get((e["pid"], e.get("tid")), "")
        # Loop and call thunks enclose the kernels they run: counting them would count twice.
        return thread.startswith("tf_XLA") and not e["name"].startswith(
            ("ThreadpoolListener", "ThunkExecutor", "end: ", "while", "conditional", "call")
        )

    per_name = collections.defaultdict(lambda: [0.0, 0])
    intervals = []
    for e in events:
        if is_kernel(e):
            dur = float(e["dur"])
            per_name[e["name"]][0] += dur
            per_name[e["name"]][1] += 1
            intervals.append((float(e["ts"]), float(e["ts"]) + dur))
    kernel_us = sum(v[0] for v in per_name.values())
    cats = collections.Counter()
    for name, (us, _) in per_name.items():
        cats[kernel_category(name)] += us
    rows = sorted(per_name.items(), key=lambda kv: -kv[1][0])[:top]
    wall_us = wall_s * 1e6
    return {
        "source": "device" if device_pids else "host XLA threads",
        "calls": calls,
        "wall_ms_per_call": wall_us / calls / 1e3,
        "kernel_ms_per_call": kernel_us / calls / 1e3,
        "busy_fraction": _union_us(intervals) / wall_us if wall_us > 0 else float("nan"),
        "kernels_per_call": sum(v[1] for v in per_name.values()) / calls,
        "category_share": {c: us / kernel_us for c, us in cats.most_common()} if kernel_us else {},
        "top": [
            {
                "name": name[:160],
                "category": kernel_category(name),
                "ms_per_call": us / calls / 1e3,
                "share": us / kernel_us,
                "calls_per_call": n / calls,
            }
            for name, (us, n) in rows
        ],
    }


def profile_calls(fn: Callable[[], object], *, iters: int = 3, top: int = 15, log_dir: str | None = None) -> dict:
    """Traces ``iters`` calls of ``fn`` (already compiled and warm; each call's result is waited
    for) and summarises them (``summarize_trace``)."""
    owned = log_dir is None
    log_dir = log_dir or tempfile.mkdtemp(prefix="acob_profile_")
    t0 = time.perf_counter()
    with jax.profiler.trace(log_dir, create_perfetto_trace=True):
        t0 = time.perf_counter()
        for _ in range(iters):
            jax.block_until_ready(fn())
        wall = time.perf_counter() - t0
    paths = sorted(
        glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True), key=os.path.getmtime
    )
    if not paths:
        raise RuntimeError(f"jax.profiler wrote no perfetto_trace.json.gz under {log_dir}")
    out = summarize_trace(paths[-1], calls=iters, wall_s=wall, top=top)
    if owned:
        import shutil

        shutil.rmtree(log_dir, ignore_errors=True)
    return out
