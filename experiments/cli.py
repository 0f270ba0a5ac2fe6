"""How every experiments script starts: absl flags, then errors a person can act on.

``run(main)`` is ``absl.app.run(main)`` with one difference: an error about the input (a bad
flag value, a missing or malformed file, a run directory that does not fit the command, a
deadline, a refused command) is printed as one line naming the problem and exits with status 1.
With ``--verbosity=1`` or higher the full traceback is shown instead, for debugging. Library
INFO lines (JAX's backend probes, orbax's per-checkpoint notes) are hidden unless the command
line sets ``--verbosity`` (``experiments.logs.quiet_library_logs``).
"""

from __future__ import annotations

import sys

from absl import app, flags

from experiments.logs import quiet_library_logs
from robots.interface import UnsafeCommand
from stream.context_store import ContextStoreError
from stream.policy import CorruptPolicy

__all__ = ["USER_ERRORS", "run", "message"]

# Errors that describe the input or the run's files, not a bug of the code.
USER_ERRORS = (
    ValueError,
    KeyError,
    OSError,
    TimeoutError,
    FloatingPointError,
    ContextStoreError,
    CorruptPolicy,
    UnsafeCommand,
)


def message(e: BaseException) -> str:
    """The error's own words on one line (a KeyError's message without its repr quotes)."""
    text = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
    return " ".join(str(text).split()) or type(e).__name__


def _verbose() -> bool:
    return "verbosity" in flags.FLAGS and flags.FLAGS["verbosity"].present and flags.FLAGS.verbosity >= 1


def run(main) -> None:
    def guarded(argv):
        quiet_library_logs()
        try:
            return main(argv)
        except USER_ERRORS as e:
            if _verbose():
                raise
            prog = sys.argv[0].rsplit("/", 1)[-1].removesuffix(".py")
            print(f"{prog}: error: {message(e)} (--verbosity=1 shows the traceback)", file=sys.stderr, flush=True)
            sys.exit(1)

    app.run(guarded)
