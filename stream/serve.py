"""Serve a policy to openpi clients: openpi's websocket protocol, msgpack-numpy, nothing pickled.

The protocol is openpi's (``openpi_client.websocket_client_policy.WebsocketClientPolicy``):
on connect the server sends its metadata (a msgpack map); each request is a msgpack-numpy
observation map; each reply is a map with ``actions`` (the chunk in env units, ``[H, A]``
float32), ``policy_version`` and ``server_timing``. An error goes back as a text message (the
client raises it) and the connection and the server keep serving.

Observation keys are the env's (``stream.task_io.TaskIO.obs_from`` reads them):

| key | shape | dtype | when |
|---|---|---|---|
| ``state`` | ``[19]`` per arm set (the env's q_t) | float | always |
| ``privileged`` | ``[P]`` (the env's task-object features) | float | privileged-observation runs |
| ``images/<camera>`` | ``[H, W, 3]`` | uint8 | image runs, every camera of the env |
| ``seed`` | scalar | int | optional: the flow noise's seed (else the server's own stream) |
| ``prompt`` | string | | optional: must be the run's instruction (it follows one) |

openpi's usual keys map onto them: ``observation/state`` -> ``state``, ``observation/image``
-> ``images/external``, ``observation/wrist_image`` -> the single wrist camera,
``observation/left_wrist_image`` / ``observation/right_wrist_image`` -> a dual-arm scene's.

Messages are decoded by a strict msgpack hook: arrays only of bool, integer and float dtypes,
their byte length checked against their shape; anything else is refused with an error naming
it. The server binds to loopback unless given another host; an optional API key is checked on
the handshake (openpi's ``Authorization: Api-Key <key>`` header).
"""

from __future__ import annotations

import asyncio
import functools
import http
import logging
import threading
import time
import traceback
from collections.abc import Callable

import jax
import msgpack
import numpy as np

from acob import policy as acob_policy
from stream.policy import PolicySubscriber, PolicyVersion

__all__ = ["BadRequest", "ServedPolicy", "PolicyServer", "packb", "unpackb", "OPENPI_ALIASES"]

log = logging.getLogger(__name__)

# A request carries one observation: 64 MiB holds any camera set at the model's image sizes.
MAX_MESSAGE_BYTES = 64 << 20
_DTYPE_KINDS = "biuf"  # bool, signed, unsigned, float: no objects, no void, no complex

OPENPI_ALIASES = {
    "observation/state": "state",
    "observation/image": "images/external",
    "observation/wrist_image": "images/wrist_cam",
    "observation/left_wrist_image": "images/left_wrist_cam",
    "observation/right_wrist_image": "images/right_wrist_cam",
}


class BadRequest(ValueError):
    """A request the server refuses: its message names the key and what was expected."""


# -- msgpack-numpy, openpi's wire format ---------------------------------------------------------
def _pack_default(obj):
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind not in _DTYPE_KINDS:
        raise TypeError(f"cannot send dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": a.dtype.str, b"shape": a.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if isinstance(obj, jax.Array):
        return _pack_default(np.asarray(obj))
    return obj


def _unpack_hook(obj):
    if b"__ndarray__" in obj or b"__npgeneric__" in obj:
        try:
            dtype = np.dtype(obj[b"dtype"])
        except (TypeError, KeyError) as e:
            raise BadRequest(f"array with an unreadable dtype: {e}") from None
        if dtype.kind not in _DTYPE_KINDS:
            raise BadRequest(f"array dtype {dtype} refused (bool, integer and float only)")
        if b"__npgeneric__" in obj:
            return dtype.type(obj[b"data"])
        shape, data = obj.get(b"shape"), obj.get(b"data")
        if not isinstance(data, bytes) or not isinstance(shape, list | tuple):
            raise BadRequest("array without bytes data and a shape")
        if any(not isinstance(n, int) or n < 0 for n in shape):
            raise BadRequest(f"array shape {shape} is not a list of sizes")
        if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(data):
            raise BadRequest(f"array of shape {tuple(shape)} and dtype {dtype} holds {len(data)} bytes")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    return obj


packb = functools.partial(msgpack.packb, default=_pack_default)
unpackb = functools.partial(msgpack.unpackb, object_hook=_unpack_hook, raw=False, strict_map_key=False)


# -- the policy behind the server ---------------------------------------------------------------
class ServedPolicy:
    """``infer(observation map) -> reply map`` of one trained policy: the library's one policy
    function (``acob.policy.act``: encode the prefix once, sample a chunk) on an observation read
    through the run's ``TaskIO``.

    ``lora``: a fixed expert LoRA (``version`` names it), or ``subscriber``: a
    ``stream.policy.PolicySubscriber`` whose active (version, LoRA) pair is read once per
    request, so one reply comes from one version (``--follow``).
    """

    def __init__(
        self,
        graphs,
        io,
        params: dict,
        *,
        lora=None,
        version: PolicyVersion | None = None,
        subscriber: PolicySubscriber | None = None,
        seed: int = 0,
        metadata: dict | None = None,
    ):
        if (lora is None) == (subscriber is None):
            raise ValueError("give a fixed lora or a subscriber, not both")
        self.io, self.params, self._lora, self._version, self.subscriber = io, params, lora, version, subscriber
        self._rng, self._count = jax.random.key(seed), 0
        env, cfg = io.env, io.cfg
        self.instruction = env.instruction
        spec = {"state": ((cfg.state_dim,), "f")}
        if io.use_images:
            for cam in env.scene.cameras:
                spec[f"images/{cam}"] = ((cfg.image_size, cfg.image_size, 3), "u")
        else:
            spec["privileged"] = ((cfg.privileged_dim,), "f")
        self.spec = spec
        self.metadata = {
            **(metadata or {}),
            "task": env.name,
            "instruction": env.instruction,
            "horizon": cfg.horizon,
            "action_dim": cfg.action_dim,
            "executed_steps": int(env.executed_steps),
            "control_hz": float(1.0 / env.control_dt),
            "observation": {
                k: {"shape": list(s), "dtype": "uint8" if d == "u" else "float32"} for k, (s, d) in spec.items()
            },
            "aliases": {a: k for a, k in OPENPI_ALIASES.items() if k in spec},
        }

        def chunk(params, lora, q, privileged, images, rng):
            obs = io.obs_from(q, privileged, images)
            return io.to_env(acob_policy.act(graphs, params, lora, obs, rng).actions[0])

        self._chunk = jax.jit(chunk)

    def active(self) -> tuple[PolicyVersion | None, object]:
        if self.subscriber is None:
            return self._version, self._lora
        got = self.subscriber.active()
        if got is None:
            raise RuntimeError("no policy received yet")
        return got

    def refresh(self) -> bool:
        """Take the newest publication now (the subscriber's thread also does, every poll)."""
        return self.subscriber is not None and self.subscriber.poll_once()

    def parse(self, request) -> dict[str, np.ndarray]:
        """The request's observation arrays by our keys, each checked; BadRequest names the fault."""
        if not isinstance(request, dict):
            raise BadRequest(f"a request is a map of observation keys, got {type(request).__name__}")
        obs, origin = {}, {}
        for key, value in request.items():
            name = OPENPI_ALIASES.get(key, key)
            if name in obs:
                raise BadRequest(f"{origin[name]!r} and {key!r} both give {name!r}")
            obs[name], origin[name] = value, key
        prompt = obs.pop("prompt", None)
        if prompt is not None and str(prompt).strip() != self.instruction:
            raise BadRequest(f"prompt {prompt!r}: this policy follows one instruction, {self.instruction!r}")
        seed = obs.pop("seed", None)
        out = {}
        for key, (shape, kind) in self.spec.items():
            if key not in obs:
                raise BadRequest(f"missing observation {key!r}: expected shape {list(shape)}; got keys {sorted(obs)}")
            a = obs.pop(key)
            a = np.asarray(a)
            if a.shape != shape or (a.dtype != np.uint8 if kind == "u" else a.dtype.kind not in "biuf"):
                want = "uint8" if kind == "u" else "float"
                raise BadRequest(
                    f"observation {key!r}: expected {want} of shape {list(shape)}, got {a.dtype} {list(a.shape)}"
                )
            if kind == "f" and not np.isfinite(a).all():
                raise BadRequest(f"observation {key!r} holds non-finite values")
            out[key] = a.astype(np.uint8 if kind == "u" else np.float32)
        if obs:
            raise BadRequest(f"unknown observation keys {sorted(obs)}; this policy reads {sorted(self.spec)}")
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
                raise BadRequest(f"seed must be an integer, got {seed!r}")
            out["seed"] = int(seed)
        return out

    def infer(self, request) -> dict:
        obs = self.parse(request)
        version, lora = self.active()
        if "seed" in obs:
            rng = jax.random.key(obs["seed"])
        else:
            rng = jax.random.fold_in(self._rng, self._count)
            self._count += 1
        images = None
        if self.io.use_images:
            images = np.stack([obs[f"images/{c}"] for c in self.io.env.scene.cameras])
        t0 = time.perf_counter()
        actions = np.asarray(self._chunk(self.params, lora, obs["state"], obs.get("privileged"), images, rng))
        return {
            "actions": actions.astype(np.float32),
            "policy_version": "stage1" if version is None else str(version),
            "server_timing": {"infer_ms": 1000.0 * (time.perf_counter() - t0)},
        }


# -- the websocket server -----------------------------------------------------------------------
class PolicyServer:
    """openpi's websocket policy server for ``policy.infer``, on its own event-loop thread.

    ``start()`` returns once the socket is bound (``port=0`` picks a free one: read ``.port``);
    ``close()`` stops it. ``serve_forever()`` blocks (the script's entry point). Requests are
    answered one at a time per connection, in order, as openpi's server does.
    """

    def __init__(
        self,
        policy: ServedPolicy,
        host: str = "127.0.0.1",
        port: int = 8000,
        *,
        api_key: str | None = None,
        log_fn: Callable[[str], None] = log.info,
    ):
        self.policy, self.host, self.port, self._key, self._log = policy, host, int(port), api_key, log_fn
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self.requests = 0
        self.errors = 0

    def _check(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._key is not None and request.headers.get("Authorization") != f"Api-Key {self._key}":
            return connection.respond(
                http.HTTPStatus.UNAUTHORIZED, "a valid Authorization: Api-Key header is required\n"
            )
        return None

    async def _handle(self, ws):
        await ws.send(packb(self.policy.metadata))
        async for message in ws:
            self.requests += 1
            try:
                if not isinstance(message, bytes):
                    raise BadRequest("requests are msgpack bytes, got a text message")
                try:
                    request = unpackb(message)
                except BadRequest:
                    raise
                except Exception as e:  # malformed msgpack of any kind
                    raise BadRequest(f"cannot decode the request as msgpack: {e}") from None
                reply = packb(self.policy.infer(request))
            except BadRequest as e:
                self.errors += 1
                await ws.send(f"bad request: {e}")
                continue
            except Exception:  # the policy failed: tell the client, keep serving
                self.errors += 1
                await ws.send(traceback.format_exc())
                continue
            await ws.send(reply)

    async def _main(self):
        from websockets.asyncio.server import serve

        self._stop = asyncio.Event()
        async with serve(
            self._handle,
            self.host,
            self.port,
            process_request=self._check,
            compression=None,
            max_size=MAX_MESSAGE_BYTES,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._log(f"serve: {self.policy.metadata['task']} on ws://{self.host}:{self.port}")
            self._ready.set()
            await self._stop.wait()

    def _run(self):
        self._loop = asyncio.new_event_loop()
        try:
            self._loop.run_until_complete(self._main())
        except BaseException as e:  # a bind failure: start() reports it
            self._error = e
            self._ready.set()
        finally:
            self._loop.close()

    def start(self) -> PolicyServer:
        self._thread = threading.Thread(target=self._run, daemon=True, name="policy-server")
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            raise OSError(f"serve: cannot listen on {self.host}:{self.port}: {self._error}") from self._error
        return self

    def close(self) -> None:
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join()

    def serve_forever(self) -> None:
        self.start()
        try:
            self._thread.join()
        except KeyboardInterrupt:
            self.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()
