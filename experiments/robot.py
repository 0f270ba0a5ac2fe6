"""Run a trained policy on a real arm (dry run unless --nodry_run).

    python -m experiments.robot --robot=ur5e --host=192.168.1.10 --run=runs/rsi_img \
        --cameras=wrist_cam=123456789,external=987654321 [--episodes=1] [--nodry_run]

The run must observe images (``experiments.train --obs=images``): a real robot has no
simulator to read object poses from. Each decision reads q_t (Eq. 21) from the arm and a frame
from every camera (RealSense, by serial, named as the task's cameras), asks the run's policy for
a chunk (the same ``ServedPolicy`` that ``experiments.serve`` serves) and executes its first H_e
actions through the safety layer (``robots/real/arm.py``). The default is a dry run: the arm is
read, the commands are printed, nothing is sent. Safety limits are the simulator's
(``robots.interface.SafetyLimits``); a force or protective stop ends the episode and waits for
the operator before recovering.
"""

from absl import flags

from experiments import cli
from experiments.logs import quiet_library_logs
from experiments.pipeline import POLICY_CHOICES, served_policy
from robots.interface import Representation
from robots.real.arm import RealArm, run_episode

_ROBOT = flags.DEFINE_enum("robot", None, ["ur5e", "fr3"], "The arm.", required=True)
_HOST = flags.DEFINE_string("host", None, "The arm's controller address.", required=True)
_RUN = flags.DEFINE_string("run", None, "Run directory of experiments.train (--obs=images).", required=True)
_POLICY = flags.DEFINE_enum("policy", "latest", POLICY_CHOICES, "Stage I's policy or the latest Stage-II one.")
_CAMERAS = flags.DEFINE_string("cameras", "", "camera=serial pairs, comma-separated, one per task camera.")
_EPISODES = flags.DEFINE_integer("episodes", 1, "Episodes to run.", lower_bound=1)
_DECISIONS = flags.DEFINE_integer("max_decisions", None, "Decisions per episode (default: the run's env).")
_DRY = flags.DEFINE_bool("dry_run", True, "Read the arm and print the commands; send nothing.")


def _cameras(spec: str, image_size: int, wanted: list[str]) -> dict:
    from robots.real.realsense import RealSenseCamera

    pairs = dict(p.split("=", 1) for p in spec.split(",") if p)
    missing = [c for c in wanted if c not in pairs]
    if missing or set(pairs) - set(wanted):
        raise ValueError(f"--cameras must name exactly the task's cameras {wanted}; got {sorted(pairs)}")
    return {name: RealSenseCamera(pairs[name], image_size) for name in wanted}


def main(argv):
    del argv
    quiet_library_logs()
    policy = served_policy(_RUN.value, _POLICY.value)
    env, io = policy.io.env, policy.io
    if not io.use_images:
        raise ValueError(
            f"--run={_RUN.value} observes the simulator's privileged object poses; a real robot needs a run "
            f"trained on images (experiments.train --obs=images)"
        )
    if len(env.slots) != 1:
        raise ValueError(f"task {env.name!r} has {len(env.slots)} arms; experiments.robot drives one")
    if not env.platform.startswith(_ROBOT.value):
        raise ValueError(f"--robot={_ROBOT.value}: task {env.name!r} runs on the {env.platform} platform")
    cams = _cameras(_CAMERAS.value, io.cfg.image_size, list(env.scene.cameras))
    rep = Representation(n_gripper=env.action_size - 6, horizon_exec=env.executed_steps)
    if _ROBOT.value == "ur5e":
        from robots.real.ur import URDriver

        driver = URDriver(_HOST.value, env.default_gains(env.slots[0].arm), dry_run=_DRY.value)
    else:
        from robots.real.franka import FrankaDriver

        driver = FrankaDriver(_HOST.value, env.default_gains(env.slots[0].arm), dry_run=_DRY.value)
    from robots.real.realsense import observe

    with RealArm(driver, rep=rep, limits=env.limits) as arm:
        for i in range(_EPISODES.value):
            out = run_episode(
                arm,
                policy.infer,
                lambda: observe(cams),
                max_decisions=_DECISIONS.value or env.max_decisions,
                executed_steps=env.executed_steps,
            )
            print(f"robot: episode {i}: {out['decisions']} decisions, stop: {out['stop']}")
            if out["stop"] and i + 1 < _EPISODES.value:
                input("robot: stopped. Make the cell safe, then press Enter to recover and go on: ")
                arm.recover()
    for cam in cams.values():
        cam.close()


if __name__ == "__main__":
    cli.run(main)
