"""Loading and summarising run directories and benchmark output, for the notebooks and docs.

runs = load_runs("runs")           # every directory below with a results.json
table = results_table(runs)        # one row per run, the results.json keys
rows = table_one(runs)             # Table I's layout: seeds pooled per task and method
print(markdown(rows))
bench = load_bench("bench.jsonl")  # experiments.bench_stream --out lines
"""

from __future__ import annotations

import csv
import glob
import json
import os

import numpy as np

from acob.metrics import mcnemar_p, paired_counts, wilson_interval
from experiments.layout import RESULT_KEYS, TrainLayout

__all__ = [
    "load_runs",
    "results_table",
    "table_one",
    "markdown",
    "plot_table_one",
    "write_report",
    "minutes_to_success",
    "label",
    "load_bench",
    "throughput_curve",
    "trial_times",
    "plot_training",
    "train_command",
    "write_summary",
]


def _json(path):
    with open(path) as f:
        return json.load(f)


def load_runs(root: str) -> list[dict]:
    """Every run under ``root`` (any depth): {"dir", "results", "episodes" [rows], "eval", "eval_stage1"}."""
    out = []
    for res in sorted(glob.glob(os.path.join(root, "**", "results.json"), recursive=True)):
        d = os.path.dirname(res)
        run = {"dir": d, "results": _json(res), "episodes": [], "eval": None, "eval_stage1": None}
        ep = TrainLayout(d).episodes_csv
        if os.path.exists(ep):
            with open(ep) as f:
                run["episodes"] = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
        for key, path in (("eval", TrainLayout(d).eval), ("eval_stage1", TrainLayout(d).eval_stage1)):
            if os.path.exists(path):
                run[key] = _json(path)
        out.append(run)
    return out


def label(run: dict) -> str:
    """The run's method and ablation, and its TD reward where its config.json gave the method
    another (``--reward``): acob with the progress reward is not the paper's method."""
    from experiments.methods import method_spec

    r = run["results"]
    name = r["method"] if r.get("ablation", "none") == "none" else f"{r['method']}-{r['ablation']}"
    path = TrainLayout(run["dir"]).config
    reward = _json(path).get("reward") if os.path.exists(path) else None
    if reward is not None and reward != method_spec(r["method"]).reward:
        name += f" ({reward} reward)"
    return name


def results_table(runs: list[dict]) -> list[dict]:
    """One row per run: its results.json's headline keys (RESULT_KEYS)."""
    return [{k: run["results"].get(k) for k in RESULT_KEYS} for run in runs]


def minutes_to_success(run: dict, level: float = 0.95, key: str = "autonomous_success_rolling") -> float | None:
    """Robot minutes of Stage II until the rolling success first reaches ``level`` (None: never)."""
    for row in run["episodes"]:
        if row.get(key, float("nan")) >= level:
            return float(row["robot_minutes"])
    return None


def _successes(ev: dict | None) -> tuple[int, int]:
    return (0, 0) if not ev else (int(ev["successes"]), int(ev["trials"]))


# TrainConfig fields that differ between seeds of one recipe (where a seed's run reads its Stage I).
_PER_SEED = ("seed", "stage1_from")


def _recipe(run: dict) -> str:
    """What makes runs seeds of one experiment: their config.json (experiments.train writes it)
    without the seed; a run without one is an experiment of its own."""
    path = TrainLayout(run["dir"]).config
    if not os.path.exists(path):
        return run["dir"]
    return json.dumps({k: v for k, v in _json(path).items() if k not in _PER_SEED}, sort_keys=True)


def table_one(runs: list[dict], level: float = 0.95) -> list[dict]:
    """Table I's layout: one row per experiment (task, method / ablation, preset, observations and
    the rest of its config.json: runs that differ in their seed alone), the seeds' evaluation
    trials pooled. Final and Stage-I success with Wilson 95% intervals, the Stage-I
    to final gain, mean successful-trial time, and per seed the robot minutes until the rolling autonomous
    success first reached ``level`` (None where it never did)."""
    groups: dict[tuple, list[dict]] = {}
    for run in runs:
        r = run["results"]
        key = (r["task"], label(run), r.get("preset", ""), r.get("obs", ""), _recipe(run))
        groups.setdefault(key, []).append(run)
    rows = []
    for (task, name, preset, obs, _), rs in sorted(groups.items(), key=lambda kv: kv[0][:4] + (str(kv[0][4]),)):
        k, n = map(sum, zip(*(_successes(r["eval"]) for r in rs)))
        k1, n1 = map(sum, zip(*(_successes(r["eval_stage1"]) for r in rs)))
        times = np.concatenate([trial_times(r) for r in rs])
        row = {
            "task": task,
            "method": name,
            "preset": preset,
            "obs": obs,
            "seeds": len(rs),
            "runs": [os.path.basename(os.path.normpath(r["dir"])) for r in rs],
            "successes": k,
            "trials": n,
            "success_rate": k / n if n else None,
            "wilson": wilson_interval(k, n) if n else None,
            "stage1_successes": k1,
            "stage1_trials": n1,
            "stage1_success_rate": k1 / n1 if n1 else None,
            "stage1_wilson": wilson_interval(k1, n1) if n1 else None,
            "mean_success_time_s": float(times.mean()) if times.size else None,
            "minutes_to_level": [minutes_to_success(r, level) for r in rs],
            "robot_minutes": [r["results"].get("train_robot_minutes") for r in rs],
        }
        online = any((m or 0) > 0 for m in row["robot_minutes"])
        row["gain"] = row["success_rate"] - row["stage1_success_rate"] if n and n1 and online else None
        # Paired against Stage I trial by trial where a seed's two evaluations ran the same resets
        # (the same number of trials from the same seed): exact one-sided McNemar over the pooled pairs.
        before, after = [], []
        for r in rs:
            ev, ev1 = r["eval"] or {}, r["eval_stage1"] or {}
            if ev.get("success") and len(ev["success"]) == len(ev1.get("success", [])):
                if ev.get("seed") is None or ev1.get("seed") is None or ev["seed"] == ev1["seed"]:
                    before += list(ev1["success"])
                    after += list(ev["success"])
        row["paired_trials"] = len(after)
        row["gained_lost"] = paired_counts(before, after) if after and online else None
        row["mcnemar_p"] = mcnemar_p(before, after) if after and online else None
        rows.append(row)
    return rows


def markdown(rows: list[dict]) -> str:
    """``table_one`` rows as a Markdown table (rates in %, Wilson 95% in brackets)."""

    def pct(x):
        return "-" if x is None else f"{100 * x:.0f}"

    def ci(w):
        return "" if w is None else f" [{pct(w[0])}, {pct(w[1])}]"

    out = [
        "| task | method | preset, obs | runs (seeds) | success % [95% CI] | Stage I % [95% CI] | gain (points) | "
        "gained / lost, mcnemar_p | mean time (s) | robot min to 95% |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        mins = ", ".join("never" if m is None else f"{m:.1f}" for m in r["minutes_to_level"])
        t = "-" if r["mean_success_time_s"] is None else f"{r['mean_success_time_s']:.1f}"
        gain = "-" if r["gain"] is None else f"{100 * r['gain']:+.0f}"
        gl = r.get("gained_lost")
        paired = "-" if gl is None else f"{gl[0]} / {gl[1]}, {r['mcnemar_p']:.3g}"
        out.append(
            f"| {r['task']} | {r['method']} | {r['preset']}, {r['obs']} | {', '.join(r.get('runs', []))} "
            f"({r['seeds']}) | "
            f"{r['successes']}/{r['trials']} = {pct(r['success_rate'])}{ci(r['wilson'])} | "
            f"{pct(r['stage1_success_rate'])}{ci(r['stage1_wilson'])} | {gain} | {paired} | {t} | {mins} |"
        )
    return "\n".join(out)


TABLE_START, TABLE_END = "<!-- table_one:start -->", "<!-- table_one:end -->"


def plot_table_one(rows: list[dict], path: str) -> str:
    """Final and Stage-I success per (task, method) with Wilson 95% intervals, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r["trials"]]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.55 * len(rows) + 2), 6.0))
    x = np.arange(len(rows))
    for off, key, wkey, color, name in (
        (-0.18, "stage1_success_rate", "stage1_wilson", "0.6", "Stage I"),
        (0.18, "success_rate", "wilson", "tab:blue", "final"),
    ):
        y = np.array([np.nan if r[key] is None else r[key] for r in rows], float)
        lo = np.array([np.nan if r[wkey] is None else r[wkey][0] for r in rows], float)
        hi = np.array([np.nan if r[wkey] is None else r[wkey][1] for r in rows], float)
        ax.bar(x + off, 100 * y, 0.36, color=color, label=name)
        ax.errorbar(x + off, 100 * y, yerr=100 * np.stack([y - lo, hi - y]), fmt="none", ecolor="k", lw=0.8)
    names = []
    for r in rows:
        more = f" + {len(r['runs']) - 1} seeds" if len(r["runs"]) > 1 else ""
        names.append(f"{r['task']}: {r['method']} ({r['preset']}, {r['obs']})\n{r['runs'][0]}{more}")
    ax.set_xticks(x, names, fontsize=6, rotation=60, ha="right")
    ax.set_ylabel("autonomous success % (Wilson 95%)", fontsize=8)
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def training_dynamics(runs: list[dict], task: str, names: list[str] | None = None) -> list[dict]:
    """The Stage-II curves of every online run of ``task`` (of those named in ``names``, by their
    directory's name, where given): {"run", "method", "minutes", "autonomous_success_rolling",
    "intervention_rate_rolling"} (episodes.csv's, over robot minutes), in the order of ``runs``;
    runs without Stage-II episodes are left out."""
    out = []
    for run in runs:
        rows, name = run["episodes"], os.path.basename(os.path.normpath(run["dir"]))
        if run["results"].get("task") != task or not rows or (names and name not in names):
            continue
        out.append(
            {
                "run": name,
                "method": label(run),
                "minutes": [r["robot_minutes"] for r in rows],
                "autonomous_success_rolling": [r.get("autonomous_success_rolling", np.nan) for r in rows],
                "intervention_rate_rolling": [r.get("intervention_rate_rolling", np.nan) for r in rows],
            }
        )
    return out


def plot_training_dynamics(
    runs: list[dict], path: str, task: str = "rubber_stopper_insertion", names: list[str] | None = None
) -> str:
    """docs/figures/training_dynamics.png: rolling autonomous success and intervention rate over
    robot minutes, one line per online run of ``task`` (``training_dynamics``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = training_dynamics(runs, task, names)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.2), sharex=True)
    colors = plt.get_cmap("tab10")
    for i, c in enumerate(curves):
        kw = {"color": colors(i % 10), "lw": 1.2, "label": f"{c['method']} ({c['run']})"}
        ax1.plot(c["minutes"], c["autonomous_success_rolling"], **kw)
        ax2.plot(c["minutes"], c["intervention_rate_rolling"], **kw)
    ax1.set_ylabel("autonomous success (rolling, 20 episodes)", fontsize=8)
    ax2.set_ylabel("intervention rate (rolling, 20 episodes)", fontsize=8)
    for ax in (ax1, ax2):
        ax.set_xlabel("robot minutes", fontsize=8)
        ax.set_ylim(-0.02, 1.02)
    ax1.set_title(f"{task}: Stage II training episodes", fontsize=9)
    if not curves:
        ax1.text(0.5, 0.5, "no online runs", ha="center", transform=ax1.transAxes)
    else:
        ax2.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def write_report(
    root: str,
    md_path: str,
    png_path: str,
    level: float = 0.95,
    dynamics_png: str | None = None,
    dynamics_task: str = "rubber_stopper_insertion",
    dynamics_runs: list[str] | None = None,
) -> list[dict]:
    """Table I of every run under ``root``: its Markdown between the table_one markers of
    ``md_path`` (appended with them where absent), its figure at ``png_path``, and with
    ``dynamics_png`` the training dynamics of every online run of ``dynamics_task`` (of those named
    in ``dynamics_runs`` where given); returns the rows."""
    from acob.atomic import atomic_write

    runs = load_runs(root)
    rows = table_one(runs, level)
    block = f"{TABLE_START}\n{markdown(rows)}\n{TABLE_END}"
    text = open(md_path).read() if os.path.exists(md_path) else ""
    if TABLE_START in text and TABLE_END in text:
        head, rest = text.split(TABLE_START, 1)
        text = head + block + rest.split(TABLE_END, 1)[1]
    else:
        text = text.rstrip("\n") + ("\n\n" if text else "") + "## Table I (generated)\n\n" + block + "\n"
    atomic_write(md_path, text)
    plot_table_one(rows, png_path)
    if dynamics_png:
        plot_training_dynamics(runs, dynamics_png, dynamics_task, dynamics_runs)
    return rows


def trial_times(run: dict, executed_steps: int = 3, control_hz: float = 15.0) -> np.ndarray:
    """Completion times (s) of the successful evaluation trials."""
    ev = run.get("eval") or {}
    ok = np.asarray(ev.get("success", []), bool)
    steps = np.asarray(ev.get("decision_steps", []), float)
    he = ev.get("executed_steps", executed_steps)  # what the evaluation ran (hil_serl: 1)
    return steps[ok] * he / control_hz if ok.size else np.zeros((0,))


def load_bench(path: str) -> list[dict]:
    """experiments.bench_stream JSON lines (one per system mode)."""
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def throughput_curve(result: dict, window_s: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """(learner time, CTA cycles/s over the trailing ``window_s``) from a mode's cycle end times."""
    t = np.asarray(result.get("cycle_end_s", []), float)
    if t.size < 2:
        return np.zeros((0,)), np.zeros((0,))
    grid = np.linspace(t[0], t[-1], min(200, t.size))
    counts = np.searchsorted(t, grid, side="right") - np.searchsorted(t, grid - window_s, side="right")
    span = np.minimum(grid - t[0], window_s)
    rate = np.where(span > 0, counts / np.maximum(span, 1e-9), np.nan)
    return grid, rate


def plot_training(run_dir: str, path: str, control: str | None = None) -> str:
    """The run's Stage-II curves over robot minutes (intervention rate per episode and its
    rolling mean; autonomous and effective success, rolling) beside both stages' evaluated
    success with Wilson intervals; saved as a PNG at ``path``. ``control``: the run directory
    of the same Stage I's control arm (``--method=stage1_only``), drawn beside it (grey):
    its rolling autonomous success and intervention rate, and its final evaluation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def one(d):
        return next(r for r in load_runs(d) if os.path.samefile(r["dir"], d))

    run = one(run_dir)
    ctrl = one(control) if control else None
    rows, res = run["episodes"], run["results"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6), gridspec_kw={"width_ratios": [2.2, 1]})
    if rows:
        t = [r["robot_minutes"] for r in rows]
        ax1.plot(t, [r["intervention_rate"] for r in rows], ".", color="tab:red", alpha=0.4, label="intervention rate")
        ax1.plot(t, [r["intervention_rate_rolling"] for r in rows], "-", color="tab:red", label="  (rolling)")
        ax1.plot(
            t,
            [r["autonomous_success_rolling"] for r in rows],
            "-",
            color="tab:green",
            label="autonomous success (rolling)",
        )
        ax1.plot(
            t,
            [r["effective_success_rolling"] for r in rows],
            "--",
            color="tab:blue",
            label="effective success (rolling)",
        )
    if ctrl is not None and ctrl["episodes"]:
        t = [r["robot_minutes"] for r in ctrl["episodes"]]
        ax1.plot(
            t,
            [r["autonomous_success_rolling"] for r in ctrl["episodes"]],
            "-",
            color="0.45",
            label="control: autonomous success (rolling)",
        )
        ax1.plot(
            t,
            [r["intervention_rate_rolling"] for r in ctrl["episodes"]],
            ":",
            color="0.45",
            label="control: intervention rate (rolling)",
        )
    ax1.set(xlabel="robot minutes (Stage II)", ylim=(-0.05, 1.05), title="Stage II training")
    ax1.legend(fontsize=7, loc="best")
    names, vals, lo, hi, colors = [], [], [], [], []
    bars = [("Stage I", res, "stage1_autonomous_success_rate", "stage1_wilson_low", "stage1_wilson_high", "tab:gray")]
    if ctrl is not None:
        bars.append(("control", ctrl["results"], "autonomous_success_rate", "wilson_low", "wilson_high", "0.7"))
    bars.append(("Stage II", res, "autonomous_success_rate", "wilson_low", "wilson_high", "tab:green"))
    for name, r, key, k_lo, k_hi, color in bars:
        if r.get(key) is not None:
            names.append(name)
            vals.append(r[key])
            lo.append(r[key] - r[k_lo])
            hi.append(r[k_hi] - r[key])
            colors.append(color)
    ax2.bar(names, vals, yerr=[lo, hi], capsize=6, color=colors)
    p = res.get("mcnemar_p")
    title = f"autonomous success ({res.get('trials', 0)} trials, Wilson 95%)"
    ax2.set(ylim=(0, 1), title=title + ("" if p is None else f"\nMcNemar p = {p:.3g} vs Stage I"))
    fig.suptitle(f"{res['task']} / {res['method']} / {res['preset']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def train_command(config: dict) -> str:
    """The ``experiments.train`` command line of a run's config.json (its non-default fields)."""
    from experiments.pipeline import TrainConfig  # local: analysis stays importable without MuJoCo

    default = TrainConfig()
    # Every field's default is the run's method's (the learner's pace follows the method); the
    # method and ablation themselves are given whenever they are not the defaults.
    of_method = TrainConfig(method=config.get("method", default.method), ablation=config.get("ablation", "none"))
    flags = []
    for k, v in config.items():
        if getattr(default if k in ("method", "ablation") else of_method, k, object()) == v:
            continue
        flags.append(f"--{k}={'' if v is None else str(v).lower() if isinstance(v, bool) else v}")
    return "python -m experiments.train " + " ".join(flags)


def write_summary(run_dir: str, machine: str, note: str = "") -> dict:
    """``summary.json`` of a finished run for docs/results/: what ran (its command), where, and
    what it measured (both evaluations with Wilson intervals, training totals)."""
    from acob.atomic import atomic_write

    run = next(r for r in load_runs(run_dir) if os.path.samefile(r["dir"], run_dir))
    config = _json(TrainLayout(run_dir).config)
    res = run["results"]

    def ev(e):
        if not e:
            return None
        return {
            "successes": e["successes"],
            "trials": e["trials"],
            "rate": e["autonomous_success_rate"],
            "wilson": [e["wilson_low"], e["wilson_high"]],
            "mean_success_time_s": e.get("mean_success_time_s"),
        }

    out = {
        "run": os.path.basename(os.path.normpath(run_dir)),
        "task": res["task"],
        "method": label(run),
        "preset": res.get("preset"),
        "obs": res.get("obs"),
        "seed": config.get("seed"),
        "command": train_command(config),
        "machine": machine,
        "stage1": ev(run["eval_stage1"]),
        "final": ev(run["eval"]),
        "train_robot_minutes": res.get("train_robot_minutes"),
        "training_episodes": res.get("training_episodes"),
        "interventions": res.get("interventions"),
        "minutes_to_95": minutes_to_success(run),
        "note": note,
    }
    atomic_write(os.path.join(run_dir, "summary.json"), json.dumps(out, indent=1))
    return out


def _rate_trend(run: str) -> str:
    """Mean per-episode intervention rate over the first and the last fifth of Stage II."""
    stream = TrainLayout(run).stream
    from stream.training_log import stage2_episodes  # loads jax: not at import

    rows = stage2_episodes(stream) if os.path.isdir(stream) else []
    if len(rows) < 2:
        return "n/a"
    k = max(1, len(rows) // 5)
    first, last = (float(np.mean([r["intervention_rate"] for r in part])) for part in (rows[:k], rows[-k:]))
    return f"{first:.3f} -> {last:.3f}"


def demo_table(res: dict, control: dict | None = None, wall_s: float | None = None, out: str | None = None) -> str:
    """The demo's table: ACoB's results beside the control arm's (``control``; None: ACoB alone).
    ``out``: the demo's directory (its acob/ and control/ runs give the intervention trends)."""

    def rate(r, key, lo, hi):
        v = r.get(key)
        return "n/a" if v is None else f"{v:.2f} [{r[lo]:.2f}, {r[hi]:.2f}]"

    def num(r, key, fmt="{:.2f}"):
        return "n/a" if r is None or r.get(key) is None else fmt.format(r[key])

    c = control
    rows = [
        ("", "acob", "control (stage1_only)" if c else ""),
        (
            "Stage-I success (Wilson 95%)",
            rate(res, "stage1_autonomous_success_rate", "stage1_wilson_low", "stage1_wilson_high"),
            "(the same Stage I)" if c else "",
        ),
        (
            "final success (Wilson 95%)",
            rate(res, "autonomous_success_rate", "wilson_low", "wilson_high"),
            rate(c, "autonomous_success_rate", "wilson_low", "wilson_high") if c else "",
        ),
        (
            "paired trials: gained / lost",
            f"{res.get('gained_trials')} / {res.get('lost_trials')}",
            f"{c.get('gained_trials')} / {c.get('lost_trials')}" if c else "",
        ),
        ("McNemar p (final > Stage I)", num(res, "mcnemar_p", "{:.4f}"), num(c, "mcnemar_p", "{:.4f}") if c else ""),
        ("operator completion (Stage II)", num(res, "operator_completion"), num(c, "operator_completion") if c else ""),
        ("interventions (low-level steps)", str(res["interventions"]), str(c["interventions"]) if c else ""),
        (
            "intervention rate (last 20 ep.)",
            f"{res['intervention_rate']:.3f}",
            f"{c['intervention_rate']:.3f}" if c else "",
        ),
        (
            "intervention rate, first -> last 20%",
            _rate_trend(os.path.join(out, "acob")) if out else "n/a",
            (_rate_trend(os.path.join(out, "control")) if out else "n/a") if c else "",
        ),
        (
            "robot minutes (Stage II)",
            f"{res['train_robot_minutes']:.2f}",
            f"{c['train_robot_minutes']:.2f}" if c else "",
        ),
        ("training episodes", str(res["training_episodes"]), str(c["training_episodes"]) if c else ""),
        ("trials per evaluation", str(res["trials"]), str(c["trials"]) if c else ""),
    ]
    if wall_s is not None:
        rows.append(("wall time (this command)", f"{wall_s / 60:.1f} min", ""))
    w = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    head = f"{res['task']} / {res['preset']}"
    lines = [f"{k:<{w}}  {a:<{w1}}  {b}".rstrip() for k, a, b in rows]
    return "\n".join([head, "-" * max(len(x) for x in lines)] + lines)
