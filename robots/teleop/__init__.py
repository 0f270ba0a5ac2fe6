"""Teleoperation interfaces of Section III-D: incremental Cartesian keyboard and isomorphic master arm.

Both emit the Eq. 21 action u_t = [delta x (6), g] of robots/interface.py, so
a human correction is stored in exactly the form a policy action takes.

- keyboard.py: KeyboardTeleop (key -> fixed task-frame increment, coarse/fine,
  gripper, take-over / hand-back), viewer key callback or ScriptedKeys.
- master_arm.py: MasterTeleop, joint correspondence to slave TCP increments,
  follow mode during policy execution.
- sim_master.py: SimMaster, a MuJoCo model of the scaled master moved by an
  OperatorScript with Tremor; dynamixel.py: the hardware master's graded
  servos and a DynamixelMaster driver (needs dynamixel-sdk, imported lazily).
- kinematics.py: slave TCP forward kinematics, the scaled master chain.
- mjslave.py: C-MuJoCo slaves (force mode like envs/, or exact kinematic).
"""

from .dynamixel import DynamixelMaster, Servo, graded_servos
from .keyboard import LAYOUTS, KeyboardTeleop, ScriptedKeys, StepSizes, parse_script
from .kinematics import SlaveKinematics, scaled_spec
from .master_arm import MasterTeleop, MisalignedMaster
from .mjslave import KinematicSlave, MjSlave
from .sim_master import OperatorScript, SimMaster, Tremor

__all__ = [
    "DynamixelMaster",
    "KeyboardTeleop",
    "KinematicSlave",
    "LAYOUTS",
    "MasterTeleop",
    "MisalignedMaster",
    "MjSlave",
    "OperatorScript",
    "ScriptedKeys",
    "Servo",
    "SimMaster",
    "SlaveKinematics",
    "StepSizes",
    "Tremor",
    "graded_servos",
    "parse_script",
    "scaled_spec",
]
