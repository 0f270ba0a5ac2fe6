"""Real arms and cameras behind the simulator's interface (optional extras; see README "Real robots").

- arm.py: ``RealArm`` (Eq. 21 state, Eq. 22 targets through ``SafeCommander``, a servo thread at the
  driver's rate, force and protective stops, dry runs) and ``run_episode``;
- ur.py: UR5e through ur-rtde (Eq. 19 in force mode); franka.py: FR3 through pylibfranka (Eq. 20
  in its torque loop); realsense.py: colour cameras through pyrealsense2.

Vendor packages are imported when a driver is built, so nothing here needs them to import.
"""
