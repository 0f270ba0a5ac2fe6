"""Separate actor and learner OS processes on one shared run directory.

``init_run`` writes ``run.json`` (everything both roles need to rebuild the
same models), the Stage-I parameters (orbax) and an empty context store. Then

    python -m stream.launch --run_dir=D --role=actor|learner|both

starts a role; ``both`` starts the two as child processes. The processes share
only files (the store, episode files and policy versions); a restarted role
picks up where the files say it was.

``run.json`` names its env factory from ``ENV_FACTORIES`` (a fixed registry): a
run directory is data, and never chooses code to import.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import subprocess
import sys
import threading
import time

import jax
import numpy as np
import orbax.checkpoint as ocp

from acob.atomic import atomic_write
from acob.checkpoint import restore
from acob.config import ACoBConfig, get_preset
from acob.state import ILState, init_acob, init_il
from stream.actor_loop import ActorConfig, ActorCore, run_actor
from stream.codec import ContextCodec, schema_mask
from stream.context_store import ContextStore
from stream.layout import RunLayout
from stream.learner_loop import LockstepGate, StreamConfig, run_learner
from stream.policy import FileTransport, PolicySubscriber, PolicyVersion, make_placer

__all__ = [
    "ENV_FACTORIES",
    "Run",
    "init_run",
    "load_run",
    "wait_for_first_policy",
    "actor_main",
    "learner_main",
    "spawn",
    "supervise",
    "main",
]

# How long a role waits for the other one's first output (the actor for a policy; the learner,
# from the CLI, for a full first batch) before it gives up, in seconds.
DEFAULT_WAIT_S = 1800.0


def _task_env(cfg, spec):
    from stream.task_io import task_env  # imports envs (MuJoCo): only for runs that act in a task

    return task_env(cfg, spec)


def _reach_env(cfg, spec):
    from stream.reach_env import reach_env

    return reach_env(cfg, spec)


# name -> factory(model config, run spec) -> stream.actor_loop.ActorEnv. "none": a run that is
# only learned from (preloaded or synthetic episodes); its actor cannot start.
ENV_FACTORIES = {"task": _task_env, "reach": _reach_env, "none": None}


@dataclasses.dataclass(frozen=True)
class Run:
    """A run directory's models and configs, rebuilt identically in both roles."""

    spec: dict
    cfg: object  # acob.config.ModelConfig
    acob: ACoBConfig
    stream: StreamConfig
    actor: ActorConfig
    acob_offline: ACoBConfig | None  # the offline stage's learner config (StreamConfig.offline_cycles)
    graphs: object  # acob.state.Graphs
    il: ILState
    codec: ContextCodec


def _tuplify(d):
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def init_run(
    run_dir: str,
    *,
    preset: str,
    env_factory: str,
    model_overrides: dict | None = None,
    acob: ACoBConfig = ACoBConfig(),
    stream: StreamConfig = StreamConfig(),
    actor: ActorConfig = ActorConfig(),
    il_state: ILState | None = None,
    use_images: bool = False,
    active_cameras=None,
    text_tokens: int | None = None,
    seed: int = 0,
    capacity: int = 1 << 16,
    extra: dict | None = None,
    acob_offline: ACoBConfig | None = None,
) -> dict:
    """Creates the run directory once (idempotent: an existing run is left as it is).

    ``env_factory`` is a name in ``ENV_FACTORIES``; that factory gets (model config, run spec)
    and returns the actor's ``ActorEnv``. ``extra`` is free-form JSON data for it.
    """
    if env_factory not in ENV_FACTORIES:
        raise ValueError(f"env_factory {env_factory!r} is not registered; known: {sorted(ENV_FACTORIES)}")
    cfg_path = RunLayout(run_dir).run_json
    if os.path.exists(cfg_path):
        with open(cfg_path) as f:
            return json.load(f)
    os.makedirs(run_dir, exist_ok=True)
    cfg = get_preset(preset, **(model_overrides or {}))
    graphs, il0 = init_il(cfg, acob, jax.random.key(seed), use_images=use_images)
    il = il_state or il0
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(os.path.abspath(RunLayout(run_dir).stage1), {"params": il.params, "lora": il.lora})
    schema = schema_mask(cfg, use_images=use_images, active_cameras=active_cameras, text_tokens=text_tokens)
    store_dtype = "bfloat16" if cfg.dtype == "bfloat16" else "float32"
    codec = ContextCodec(cfg, schema, np.float32)
    ContextStore.create(RunLayout(run_dir).contexts, codec.record_shape, store_dtype, capacity=capacity).close()
    spec = {
        "preset": preset,
        "model_overrides": model_overrides or {},
        "env_factory": env_factory,
        "acob": dataclasses.asdict(acob),
        "stream": dataclasses.asdict(stream),
        "acob_offline": None if acob_offline is None else dataclasses.asdict(acob_offline),
        "actor": dataclasses.asdict(actor),
        "use_images": use_images,
        "schema": schema.tolist(),
        "store_dtype": store_dtype,
        "seed": seed,
        "extra": extra or {},
    }
    atomic_write(cfg_path, json.dumps(spec, indent=1))  # last: a run.json means a complete run directory
    return spec


def load_run(run_dir: str) -> Run:
    """The run directory's models and configs, identical in both roles."""
    path = RunLayout(run_dir).run_json
    try:
        with open(path) as f:
            spec = json.load(f)
        if spec.get("env_factory") not in ENV_FACTORIES:
            raise ValueError(
                f"env_factory {spec.get('env_factory')!r} is not registered; known: "
                f"{sorted(ENV_FACTORIES)} (a run file names a factory, it never imports code)"
            )
        cfg = get_preset(spec["preset"], **_tuplify(spec["model_overrides"]))
        # A run file written before ACoBConfig.bc_rows existed imitated every row of its batches.
        acob = ACoBConfig(**{"bc_rows": "batch", **_tuplify(spec["acob"])})
        off = spec.get("acob_offline")
        acob_offline = None if off is None else ACoBConfig(**{"bc_rows": "batch", **_tuplify(off)})
        stream, actor = StreamConfig(**spec["stream"]), ActorConfig(**spec["actor"])
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file (make the run with stream.launch.init_run)") from None
    except (ValueError, TypeError, KeyError) as e:  # a hand-edited or foreign run file
        raise ValueError(f"{path}: {e}") from None
    graphs, il = init_il(cfg, acob, jax.random.key(spec["seed"]), use_images=spec["use_images"])
    with ocp.StandardCheckpointer() as ckpt:
        target = {"params": il.params, "lora": il.lora}
        restored = restore(ckpt, os.path.abspath(RunLayout(run_dir).stage1), target, RunLayout(run_dir).stage1)
    il = il.replace(params=restored["params"], lora=restored["lora"])
    store_dtype = np.dtype("float32") if spec["store_dtype"] == "float32" else None
    if store_dtype is None:
        import ml_dtypes

        store_dtype = np.dtype(ml_dtypes.bfloat16)
    codec = ContextCodec(cfg, np.asarray(spec["schema"], bool), store_dtype)
    return Run(
        spec=spec,
        cfg=cfg,
        acob=acob,
        stream=stream,
        actor=actor,
        acob_offline=acob_offline,
        graphs=graphs,
        il=il,
        codec=codec,
    )


def learner_main(
    run_dir: str,
    *,
    max_cycles=None,
    max_seconds=None,
    stop=None,
    log=print,
    on_metrics=None,
    wait_s: float | None = None,
    listen: str | None = None,
    token: str | None = None,
    tls: tuple[bytes, bytes] | None = None,
    net=None,
) -> dict:
    """The learner role: CTA cycles until ``max_cycles``, ``max_seconds`` or ``stop``; waits at
    most ``wait_s`` for its first full batch of experience (None: as long as it takes).

    ``listen`` (HOST:PORT): also serve actors on other hosts (stream.receiver.LearnerServer, with
    the shared ``token``, TLS from ``tls`` = (key, certificate) PEM bytes, settings ``net``)."""
    r = load_run(run_dir)
    server = None
    if listen is not None:
        from stream.net import NetConfig
        from stream.receiver import LearnerServer

        server = LearnerServer(run_dir, listen, token=token, tls=tls, cfg=net or NetConfig(), log=log).start()
    try:
        return _learn(r, run_dir, max_cycles, max_seconds, stop, log, on_metrics, wait_s)
    finally:
        if server is not None:
            server.stop()


def _learn(r: Run, run_dir, max_cycles, max_seconds, stop, log, on_metrics, wait_s) -> dict:
    keep_prefix = r.stream.mode == "no_kv_cache"
    summary = run_learner(
        run_dir,
        r.graphs,
        r.acob,
        r.stream,
        r.codec,
        lambda: init_acob(r.graphs, r.il, r.acob, jax.random.key(r.spec["seed"] + 1), keep_prefix=keep_prefix),
        max_cycles=max_cycles,
        max_seconds=max_seconds,
        stop=stop,
        log=log,
        on_metrics=on_metrics,
        data_wait_s=wait_s,
        acob_offline=r.acob_offline,
    )
    summary.pop("state", None)
    return summary


def transport_error(transport) -> Exception | None:
    """A transport's refusal no retry cures (a network transport's bad token), else None."""
    return getattr(transport, "error", None)


def wait_for_first_policy(
    subscriber: PolicySubscriber,
    stop: threading.Event,
    *,
    wait_s: float | None,
    where: str,
    log=print,
    say_every_s: float = 30.0,
    failed=lambda: None,
) -> None:
    """Blocks until a policy version is active; says so every ``say_every_s`` while it waits
    and raises TimeoutError after ``wait_s`` (None: waits as long as it takes), or at once what
    ``failed()`` returns (the transport's refusal)."""
    t0 = last = time.monotonic()
    while subscriber.active() is None and not stop.is_set():  # the learner publishes at start
        if (err := failed()) is not None:
            raise err
        now = time.monotonic()
        if now - last >= say_every_s:  # said before giving up, however late this check runs
            log(f"actor: waiting for the learner's first policy in {where} ({now - t0:.0f} s)")
            last = now
        if wait_s is not None and now - t0 > wait_s:
            raise TimeoutError(
                f"actor: no policy was published in {where} within {wait_s:g} s; "
                f"is the learner running? (python -m stream.launch --role=learner)"
            )
        stop.wait(0.05)


def actor_main(
    run_dir: str,
    *,
    episodes=None,
    stop=None,
    log=print,
    on_episode=None,
    wait_s: float | None = DEFAULT_WAIT_S,
    num_robots: int | None = None,
    learner: str | None = None,
    token: str | None = None,
    tls_ca: bytes | None = None,
    net=None,
    seed_offset: int = 0,
    phase_s: dict | None = None,
) -> list:
    """The actor role: acts until ``episodes`` are committed or ``stop``; waits at most
    ``wait_s`` for the learner's first policy. ``num_robots``: simulated robots side by side
    (default: the run's ActorConfig); ``seed_offset`` is added to the run's actor seed (each
    of several actors needs its own).

    ``learner`` (HOST:PORT): the learner runs on another host (``learner_main(listen=...)``).
    ``run_dir`` is then this host's own copy (made from the learner's on first use), where
    episodes are committed before they are uploaded; the call returns once all of them are on
    the learner (or raises TimeoutError after ``wait_s`` without progress, leaving the rest for
    the next start). ``token``: the shared token; ``tls_ca``: PEM root certificates for TLS.
    ``phase_s``: filled with the wall seconds of each of ``stream.actor_loop.PHASES``."""
    act = dict(episodes=episodes, stop=stop, log=log, on_episode=on_episode, wait_s=wait_s, num_robots=num_robots)
    act.update(seed_offset=seed_offset, phase_s=phase_s)
    if learner is not None:
        return _remote_actor(run_dir, learner, token, tls_ca, net, act)
    return _act(run_dir, FileTransport(RunLayout(run_dir).policy), None, **act)


def _remote_actor(run_dir, learner, token, tls_ca, net, act: dict) -> list:
    from stream.net import NetConfig
    from stream.remote import EpisodeUploader, LearnerClient, RemotePolicyTransport, clone_run

    client = LearnerClient(learner, token, tls_ca=tls_ca, cfg=net or NetConfig())
    try:
        clone_run(client, run_dir, wait_s=act["wait_s"], log=act["log"])
        client.for_run(run_dir)
        transport = RemotePolicyTransport(client, log=act["log"])
        uploader = EpisodeUploader(run_dir, client, log=act["log"]).start()
        try:
            out = _act(run_dir, transport, uploader, **act)
            wait_s = act["wait_s"]
            if not uploader.drain(timeout=wait_s):
                raise TimeoutError(
                    f"actor: {uploader.pending()} committed episodes not yet on the learner at {learner} after "
                    f"{wait_s:g} s; they stay in {run_dir} and go up when the actor next starts"
                )
            return out
        finally:
            uploader.close()
            transport.close()
    finally:
        client.close()


def _files_stamp(spec: dict) -> tuple:
    """(absolute path, mtime, size) of each file the env factory reads (``extra``'s paths: the norm
    stats): a file rewritten in this process builds a new ActorEnv instead of reusing a stale one."""
    out = []
    for v in sorted(map(str, spec.get("extra", {}).values())):
        if os.path.isfile(v):
            st = os.stat(v)
            out.append((os.path.abspath(v), st.st_mtime_ns, st.st_size))
    return tuple(out)


@functools.lru_cache(maxsize=4)
def _robot_env(factory: str, cfg, spec_json: str, files: tuple):
    """The run's ActorEnv, built once per process and run spec: a second actor in one process
    (the benchmark's passes, a restarted actor thread) reuses its compiled functions instead of
    compiling them again inside its timed episodes. Robots act through ``for_robot`` copies, so
    no operator state outlives an actor."""
    return ENV_FACTORIES[factory](cfg, json.loads(spec_json))


def _act(
    run_dir, transport, uploader, *, episodes, stop, log, on_episode, wait_s, num_robots, seed_offset, phase_s=None
) -> list:
    r = load_run(run_dir)
    factory = ENV_FACTORIES[r.spec["env_factory"]]
    if factory is None:
        raise ValueError(f"{run_dir}/run.json: env_factory 'none' has no env to act in")
    actor = r.actor if num_robots is None else dataclasses.replace(r.actor, num_robots=int(num_robots))
    actor = dataclasses.replace(actor, seed=actor.seed + int(seed_offset))
    # Each robot its own operator, all of them (and later actors of this process) one set of programs.
    template = _robot_env(r.spec["env_factory"], r.cfg, json.dumps(r.spec, sort_keys=True), _files_stamp(r.spec))
    ae = [template.for_robot() for _ in range(actor.num_robots)]
    lora_like = r.il.lora["expert"]
    subscriber = PolicySubscriber(transport, make_placer(lora_like), log=log)
    stop = stop or threading.Event()
    where = RunLayout(run_dir).policy if uploader is None else f"the stream of {transport.client.address}"
    try:
        wait_for_first_policy(
            subscriber, stop, wait_s=wait_s, where=where, log=log, failed=functools.partial(transport_error, transport)
        )
    except BaseException:
        subscriber.close()
        raise
    core = ActorCore(r.graphs, r.il.params["prefix"], r.il.params["expert"], subscriber)
    ready = None
    if uploader is not None:  # the learner on another host: its word, and every episode of ours on it

        def ready():
            return transport.learner_ready() and uploader.pending() == 0

    gate = LockstepGate(run_dir, r.stream, subscriber, stop, log, ready=ready) if r.stream.lockstep else None

    def before_episode():
        for part in (uploader, transport if uploader is not None else None):
            if part is not None and part.error is not None:  # a bad token: no retry cures it
                raise part.error
        if gate is not None:
            gate.wait()

    try:
        return run_actor(
            run_dir,
            ae,
            core,
            r.codec,
            actor,
            critic_dims=r.cfg.critic_dims(),
            critic_steps=r.cfg.critic_steps(),
            correction_eps=r.acob.correction_eps,
            before_episode=before_episode,
            episodes=episodes,
            stop=stop,
            log=log,
            on_episode=on_episode,
            phase_s=phase_s,
        )
    finally:
        subscriber.close()


def run_in_process(
    run_dir: str,
    *,
    robot_minutes: float,
    extra_cycles: int = 0,
    on_episode=None,
    on_metrics=None,
    log=print,
    idle_s: float = 60.0,
    num_actors: int = 1,
    ray_address: str | None = None,
) -> dict:
    """Both roles in this process (the learner on a thread, the actor here) until ``robot_minutes``
    of summed robot time are committed; -> the learner's summary. With ``num_actors`` > 1 (or a
    ``ray_address``) the actors are a Ray fleet instead (stream.fleet), whose robot time sums.

    A paced learner (``StreamConfig.updates_per_robot_s``) then gets the CTA cycles the committed
    robot time allows, plus ``extra_cycles`` (an offline stage's), before it is stopped: a real robot
    would have run while they were computed. It is stopped sooner if it reports no cycle for
    ``idle_s``. ``on_episode(summary)`` after each committed episode; ``on_metrics(step, metrics)``
    after each learner cycle. An error on the learner's thread is raised here.
    """
    from stream.training_log import committed_robot_minutes

    stop, actor_stop = threading.Event(), threading.Event()  # learner's, actor's
    box: dict = {}

    def metrics(step, m):
        box["step"], box["t_metrics"] = step, time.perf_counter()
        if on_metrics is not None:
            on_metrics(step, m)

    def learner():
        try:
            box["learner"] = learner_main(run_dir, stop=stop, log=log, on_metrics=metrics)
        except BaseException as e:  # surfaced in the caller's thread
            box["error"] = e
            stop.set()
            actor_stop.set()

    with open(RunLayout(run_dir).run_json) as f:  # the configs only: load_run would build the models too
        sc = StreamConfig(**json.load(f)["stream"])
    # Robot minutes read once from the committed episodes, then counted from each new episode's
    # summary (its executed control periods, as the committed file holds them): re-reading every
    # episode file after each commit would make a run's bookkeeping quadratic in its episodes.
    box["minutes"] = committed_robot_minutes(run_dir)

    def episode(summary):
        box["minutes"] += summary["low_level_steps"] / sc.control_hz / 60.0
        if on_episode is not None:
            on_episode(summary)
        if box["minutes"] >= robot_minutes:
            actor_stop.set()

    th = threading.Thread(target=learner, name="learner", daemon=True)
    th.start()
    try:
        if num_actors > 1 or ray_address is not None:
            _fleet(run_dir, sc, num_actors, ray_address, episode, actor_stop, log)
        else:
            # No wait limit: the learner is on a thread here, and its end or error stops the actor
            # (an offline stage, conrft's, publishes nothing for as long as it takes).
            actor_main(run_dir, stop=actor_stop, log=lambda s: None, on_episode=episode, wait_s=None)
        if sc.updates_per_robot_s and "error" not in box:
            target = sc.updates_per_robot_s * box["minutes"] * 60.0 + extra_cycles
            box["t_metrics"] = time.perf_counter()
            while th.is_alive() and box.get("step", 0) < target and time.perf_counter() - box["t_metrics"] < idle_s:
                time.sleep(0.1)
    finally:
        stop.set()
        th.join()
    if "error" in box:
        raise box["error"]
    return box.get("learner", {})


def _fleet(run_dir, sc, num_actors, ray_address, on_episode, stop, log) -> list[dict]:
    """A Ray fleet's actors until ``stop``; ``on_episode`` gets each upload as an actor's summary."""
    from stream.fleet import Fleet
    from stream.learner_loop import robot_steps_of

    lock = threading.Lock()  # the server commits uploads on several threads

    def committed(c):
        with lock:
            _summarize_upload(c)

    def _summarize_upload(c):
        cols = c["columns"]
        versions = sorted({PolicyVersion(int(e), int(s)) for e, s in zip(cols["policy_epoch"], cols["policy_step"])})
        summary = {
            "episode": c["episode"],
            "actor": c["actor"],
            "robot": int(cols["robot"][0]) if "robot" in cols else 0,
            "success": bool(cols["success"][0]),
            "decisions": len(cols["ctx_id"]),
            "low_level_steps": robot_steps_of(c["episode"], cols, sc),
            "policy_versions": versions,
        }
        on_episode(summary)

    fleet = Fleet(run_dir, num_actors, ray_address=ray_address, on_commit=committed, log=log)
    try:
        while not stop.wait(0.2):
            fleet.check()
    finally:
        out = fleet.stop()
    return out


def spawn(run_dir: str, role: str, *extra: str, **popen_kw) -> subprocess.Popen:
    """Starts one role as a child process (``python -m stream.launch``)."""
    if role not in ("actor", "learner"):
        raise ValueError(f"role must be 'actor' or 'learner', got {role!r}")
    cmd = [sys.executable, "-m", "stream.launch", f"--run_dir={run_dir}", f"--role={role}", *extra]
    return subprocess.Popen(cmd, **popen_kw)


def supervise(procs: dict[str, subprocess.Popen], *, log=print, poll_s: float = 0.2) -> int:
    """Waits on the roles of ``--role=both``: when the learner ends, the actor is stopped and the
    learner's code returned; when a role dies (non-zero exit), the other is stopped and its
    code returned, with one line naming it. An actor that finishes its episodes leaves the
    learner running to its own limits."""
    live = dict(procs)
    try:
        while True:
            for name, p in list(live.items()):
                code = p.poll()
                if code is None:
                    continue
                del live[name]
                if code != 0 or name == "learner":
                    if code != 0:
                        log(
                            f"stream.launch: the {name} exited with code {code}; stopping the "
                            f"{' and '.join(live) or 'rest'}"
                        )
                    return code
            time.sleep(poll_s)
    finally:
        for p in live.values():
            p.terminate()
        for p in live.values():
            p.wait()


def main(argv=None) -> int:
    """``python -m stream.launch --run_dir=D --role=actor|learner|both [--episodes N] [--num_robots N]
    [--max_cycles N] [--max_seconds S] [--wait_s S]``; across hosts ``--role=learner
    --listen=HOST:PORT`` and ``--role=actor --learner=HOST:PORT`` (token in $VLA_STREAM_TOKEN or
    ``--token_file``; TLS with ``--tls_cert/--tls_key`` and ``--tls_ca``); returns the exit code."""
    import argparse

    def checked(name, kind, what, ok, bound):
        """An argparse type: ``kind(text)`` satisfying ``ok``, else one line naming the flag."""

        def parse(text):
            try:
                v = kind(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"--{name} must be {what}, got {text!r}") from None
            if not ok(v):
                raise argparse.ArgumentTypeError(f"--{name} must be {bound}, got {v}")
            return v

        return parse

    def count(name):
        return checked(name, int, "an integer", lambda v: v >= 0, ">= 0")

    def seconds(name):
        return checked(name, float, "a number of seconds", lambda v: v > 0, "> 0")

    p = argparse.ArgumentParser(prog="python -m stream.launch", description=main.__doc__)
    p.add_argument("--run_dir", required=True, help="run directory made by stream.launch.init_run")
    p.add_argument("--role", choices=("actor", "learner", "both"), default="both")
    p.add_argument("--episodes", type=count("episodes"), default=None, help="actor: stop after this many episodes")
    p.add_argument(
        "--num_robots",
        type=checked("num_robots", int, "an integer", lambda v: v >= 1, ">= 1"),
        default=None,
        help="actor: simulated robots side by side (default: the run's)",
    )
    p.add_argument(
        "--max_cycles", type=count("max_cycles"), default=None, help="learner: stop after this many CTA cycles"
    )
    p.add_argument(
        "--max_seconds", type=seconds("max_seconds"), default=None, help="learner: stop after this many seconds"
    )
    p.add_argument(
        "--wait_s",
        type=seconds("wait_s"),
        default=DEFAULT_WAIT_S,
        help="give up when the other role has not produced anything for this long: the actor "
        "waiting for a first policy, the learner for a first full batch",
    )
    p.add_argument(
        "--num_actors",
        type=checked("num_actors", int, "an integer", lambda v: v >= 1, ">= 1"),
        default=1,
        help="both: this many actors as a Ray fleet feeding the learner (with --robot_minutes)",
    )
    p.add_argument("--ray_address", default=None, help="both: the Ray cluster the fleet joins (default: a local one)")
    p.add_argument(
        "--robot_minutes",
        type=checked("robot_minutes", float, "a number", lambda v: v > 0, "> 0"),
        default=None,
        help="both, with a fleet: stop once this much robot time (summed over actors) is committed",
    )
    p.add_argument("--listen", default=None, help="learner: serve actors on other hosts at HOST:PORT (PORT: loopback)")
    p.add_argument("--learner", default=None, help="actor: the learner host's HOST:PORT (run_dir is this host's copy)")
    p.add_argument("--token_file", default=None, help="file holding the shared token (else $VLA_STREAM_TOKEN)")
    p.add_argument("--tls_cert", default=None, help="learner: PEM certificate chain for TLS (with --tls_key)")
    p.add_argument("--tls_key", default=None, help="learner: PEM private key for TLS")
    p.add_argument("--tls_ca", default=None, help="actor: PEM root certificates that sign the learner's (TLS)")
    a = p.parse_args(argv)
    remote_actor = a.role == "actor" and a.learner is not None
    if not remote_actor and not os.path.exists(RunLayout(a.run_dir).run_json):
        p.error(f"--run_dir={a.run_dir}: no run.json (make the run with stream.launch.init_run)")
    if a.role == "both" and (a.listen or a.learner):
        p.error("--listen goes with --role=learner and --learner with --role=actor")
    fleet = a.num_actors > 1 or a.ray_address is not None
    if fleet and (a.role != "both" or a.robot_minutes is None):
        p.error("a Ray fleet (--num_actors > 1, --ray_address) runs with --role=both and --robot_minutes")
    if bool(a.tls_cert) != bool(a.tls_key):
        p.error("--tls_cert and --tls_key go together")

    def say(s):
        return print(s, flush=True)

    def pem(path, flag):
        try:
            with open(path, "rb") as f:
                return f.read()
        except OSError as e:
            raise FileNotFoundError(f"--{flag}={path}: {e.strerror}") from None

    try:
        net = {}
        if a.listen or a.learner:
            from stream.net import parse_address, read_token

            net["token"] = read_token(a.token_file)
        if a.role == "actor":
            if a.learner:
                net["learner"] = parse_address(a.learner, flag="learner")
                net["tls_ca"] = a.tls_ca and pem(a.tls_ca, "tls_ca")
            actor_main(a.run_dir, episodes=a.episodes, log=say, wait_s=a.wait_s, num_robots=a.num_robots, **net)
            return 0
        if a.role == "learner":
            if a.listen:
                net["listen"] = parse_address(a.listen, flag="listen", listen=True)
                net["tls"] = a.tls_cert and (pem(a.tls_key, "tls_key"), pem(a.tls_cert, "tls_cert"))
            summary = learner_main(
                a.run_dir, max_cycles=a.max_cycles, max_seconds=a.max_seconds, log=say, wait_s=a.wait_s, **net
            )
            print(json.dumps(summary), flush=True)
            return 0
    except (TimeoutError, ValueError, FloatingPointError, FileNotFoundError, OSError) as e:  # OSError: a link refused
        print(f"stream.launch --role={a.role}: {e}", file=sys.stderr, flush=True)
        return 1

    if fleet:
        try:
            summary = run_in_process(
                a.run_dir, robot_minutes=a.robot_minutes, num_actors=a.num_actors, ray_address=a.ray_address, log=say
            )
        except (TimeoutError, ValueError, FloatingPointError, FileNotFoundError, OSError) as e:
            print(f"stream.launch --role=both: {e}", file=sys.stderr, flush=True)
            return 1
        summary.pop("state", None)
        print(json.dumps(summary), flush=True)
        return 0

    def opt(k, v):
        return [f"--{k}={v}"] if v is not None else []

    learner = spawn(
        a.run_dir,
        "learner",
        *opt("max_seconds", a.max_seconds),
        *opt("max_cycles", a.max_cycles),
        *opt("wait_s", a.wait_s),
    )
    actor = spawn(
        a.run_dir, "actor", *opt("episodes", a.episodes), *opt("wait_s", a.wait_s), *opt("num_robots", a.num_robots)
    )
    return supervise({"learner": learner, "actor": actor}, log=lambda s: print(s, file=sys.stderr, flush=True))


if __name__ == "__main__":
    sys.exit(main())
