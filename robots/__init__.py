"""Hardware-shaped code: arm and end-effector specs, controllers (Eqs. 19-20), state/action (Eqs. 21-22).

- ``robots.get("ur5e" | "fr3")``: an ArmSpec whose ``.mjcf()`` and ``.urdf()``
  come from one definition (chain.py; data in ur5e.py, fr3.py, dh.py).
- ``robots.get_end_effector("pgi_140_80" | "linker_l20")``: gripper / hand specs
  mounted with ``ArmSpec.mjcf(ee=...)`` (pgi.py, linker_l20.py).
- control.py: Eq. 19 (UR force mode) and Eq. 20 (Franka impedance), numpy or jax, and their
  ``Gains``; so3.py.
- scene.py: the paper's platforms with cameras, wrist F/T sensors, table, task objects.
- sim.py: reading TCP state and wrist wrench from MuJoCo / MJX, writing torques; ``Names`` (ids by name).
- mjx_arm.py: one mounted arm in an MJX scene for envs/: ids, readings, controller torques, IK.
- interface.py: Eq. 21 state/action vectors, Eq. 22 delta decoding, safety checks.
"""

from __future__ import annotations

from .quiet import quiet_mjx

quiet_mjx()  # before anything imports mujoco.mjx: its Warp probe prints on every command

from .chain import ArmSpec  # noqa: E402
from .fr3 import fr3
from .linker_l20 import LinkerL20
from .pgi import PGI14080
from .ur5e import ur5e

ARMS = {"ur5e": ur5e, "fr3": fr3}
END_EFFECTORS = {PGI14080.name: PGI14080, LinkerL20.name: LinkerL20}


def get(name: str, prefix: str = "") -> ArmSpec:
    """The arm spec called ``name``; ``prefix`` namespaces its MJCF/URDF names (e.g. "left_")."""
    if name not in ARMS:
        raise KeyError(f"unknown arm {name!r}; known: {sorted(ARMS)}")
    return ARMS[name]().with_prefix(prefix)


def get_end_effector(name: str, **kwargs):
    """An end-effector spec ("pgi_140_80", "linker_l20") to pass as ``ee=`` to ``ArmSpec.mjcf``."""
    if name not in END_EFFECTORS:
        raise KeyError(f"unknown end effector {name!r}; known: {sorted(END_EFFECTORS)}")
    return END_EFFECTORS[name](**kwargs)


__all__ = ["ARMS", "END_EFFECTORS", "ArmSpec", "LinkerL20", "PGI14080", "get", "get_end_effector"]
