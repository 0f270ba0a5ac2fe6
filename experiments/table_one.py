"""The paper's Table I from committed runs: seeds pooled, Wilson 95% intervals, paired McNemar
against Stage I, robot minutes to 95%.

    python -m experiments.table_one --report=docs/results

regenerates the table between the ``table_one`` markers of docs/results.md (``--md``) and the
figure docs/figures/table_one.png (``--png``), and the training dynamics of every online run of
the stopper, docs/figures/training_dynamics.png (``--dynamics_png``), from every run directory
under --report that holds a results.json (experiments.analysis.table_one).
"""

from absl import flags

from experiments import cli
from experiments.analysis import markdown, write_report

_REPORT = flags.DEFINE_string("report", "docs/results", "Directory of runs (any depth) to tabulate.")
_MD = flags.DEFINE_string("md", "docs/results.md", "Markdown file whose table_one block is replaced.")
_PNG = flags.DEFINE_string("png", "docs/figures/table_one.png", "Figure path.")
_LEVEL = flags.DEFINE_float("level", 0.95, "Rolling success level for 'robot minutes to'.")
_DYNAMICS = flags.DEFINE_string(
    "dynamics_png", "docs/figures/training_dynamics.png", "Training-dynamics figure path ('' for none)."
)
_DYNAMICS_TASK = flags.DEFINE_string("dynamics_task", "rubber_stopper_insertion", "Task of the training dynamics.")
_DYNAMICS_RUNS = flags.DEFINE_list(
    "dynamics_runs", [], "Run directory names the training dynamics draw (default: every online run of the task)."
)


def main(argv):
    del argv
    rows = write_report(
        _REPORT.value,
        _MD.value,
        _PNG.value,
        _LEVEL.value,
        dynamics_png=_DYNAMICS.value,
        dynamics_task=_DYNAMICS_TASK.value,
        dynamics_runs=_DYNAMICS_RUNS.value or None,
    )
    print(markdown(rows))
    figs = ", ".join(p for p in (_PNG.value, _DYNAMICS.value) if p)
    print(f"table_one: {len(rows)} rows -> {_MD.value}, {figs}")


if __name__ == "__main__":
    cli.run(main)
