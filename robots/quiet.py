"""mujoco-mjx probes for its optional Warp backend at import and prints two lines when Warp is
absent ("Failed to import warp", "... mujoco_warp"), on every command. ``quiet_mjx()`` makes
that probe silent: it imports the probe module once with stdout captured, unless the Warp
implementation is asked for (``MJX_IMPL=warp`` in the environment), where the message helps.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys

__all__ = ["quiet_mjx"]


def quiet_mjx() -> None:
    if "mujoco.mjx.warp" in sys.modules or os.environ.get("MJX_IMPL", "").lower() == "warp":
        return
    with contextlib.redirect_stdout(io.StringIO()):
        import mujoco.mjx.warp  # noqa: F401
