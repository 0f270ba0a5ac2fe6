"""The paper's Table I from committed runs: seeds pooled, Wilson 95% intervals, paired McNemar
against Stage I, robot minutes to 95%.

    python -m experiments.table_one --report=docs/results

regenerates the table between the ``table_one`` markers of docs/results.md (``--md``) and the
figure docs/figures/table_one.png (``--png``) from every run directory under --report that holds
a results.json (experiments.analysis.table_one).
"""

from absl import flags

from experiments import cli
from experiments.analysis import markdown, write_report

_REPORT = flags.DEFINE_string("report", "docs/results", "Directory of runs (any depth) to tabulate.")
_MD = flags.DEFINE_string("md", "docs/results.md", "Markdown file whose table_one block is replaced.")
_PNG = flags.DEFINE_string("png", "docs/figures/table_one.png", "Figure path.")
_LEVEL = flags.DEFINE_float("level", 0.95, "Rolling success level for 'robot minutes to'.")


def main(argv):
    del argv
    rows = write_report(_REPORT.value, _MD.value, _PNG.value, _LEVEL.value)
    print(markdown(rows))
    print(f"table_one: {len(rows)} rows -> {_MD.value}, {_PNG.value}")


if __name__ == "__main__":
    cli.run(main)
