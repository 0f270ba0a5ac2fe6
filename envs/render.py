"""Camera images of an env's scene, rendered on the host with mujoco.Renderer.

- ``select_gl()``: the OpenGL backend, chosen once per process before the first context.
- ``Renderer``: one model's cameras at one image size; ``renderer(data)`` gives uint8 H x W x 3
  images by camera name for anything with qpos, mocap_pos and mocap_quat (an mjx.Data).
- ``stacked_images(renderer, data)``: those images stacked in camera order (host side).
- ``camera_images(renderer, d)``: the same from inside jit/vmap (a host callback), stacked in camera
  order: the env's obs["images"].
- ``with_images`` / ``with_host_images`` / ``rendered``: an env State with obs["images"] added
  inside a trace, on the host, or after a compiled camera-free reset or step (every image an env
  makes comes from here).
"""

from __future__ import annotations

import atexit
import dataclasses
import functools
import os
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from .base import State

_GL_SELECTED: str | None = None


def select_gl() -> str:
    """Pick the OpenGL backend of mujoco.Renderer once per process, before the first context exists.

    mujoco reads MUJOCO_GL when it is imported; if it was unset then, mujoco would try GLFW, which
    needs a display. On a headless Linux host this picks MUJOCO_GL if it has been set since, else
    EGL when a GPU device is present and OSMesa (software rendering, CPU only; Debian/Ubuntu
    package libosmesa6) otherwise. The choice has to be made up front: after one failed context
    creation another backend cannot be loaded into the same process. Returns the backend's name.
    """
    global _GL_SELECTED
    import ctypes.util

    from mujoco.rendering.classic import gl_context

    at_import = getattr(gl_context, "_MUJOCO_GL", os.environ.get("MUJOCO_GL", "")).lower()
    if _GL_SELECTED or at_import or sys.platform != "linux":
        return _GL_SELECTED or at_import or "default"
    name = os.environ.get("MUJOCO_GL", "").lower()  # set after mujoco was imported
    if name not in ("egl", "osmesa"):
        if os.environ.get("DISPLAY"):
            _GL_SELECTED = "glfw"
            return _GL_SELECTED
        gpu = any(os.path.exists(p) for p in ("/dev/nvidia0", "/dev/dri/renderD128"))
        name = "egl" if gpu or not ctypes.util.find_library("OSMesa") else "osmesa"
    try:
        if name == "egl":
            from mujoco.egl import GLContext
        else:
            from mujoco.osmesa import GLContext
    except ImportError as e:  # PyOpenGL already bound to another platform
        raise RuntimeError(
            f"cannot load the {name} GL backend ({e}); set MUJOCO_GL and PYOPENGL_PLATFORM before importing mujoco"
        ) from e
    gl_context.GLContext = GLContext
    os.environ["MUJOCO_GL"] = _GL_SELECTED = name
    return name


class Renderer:
    """Square images of one model's cameras (wrist cameras first, as robots.scene lists them).

    The GL context is made on first use, so an env that never renders never needs one.
    """

    def __init__(self, model: mujoco.MjModel, size: int, cameras: tuple[str, ...]):
        self.model, self.size, self.cameras = model, size, tuple(cameras)
        self._renderer = self._data = None

    def __call__(self, data, cameras=None, segmentation: bool = False) -> dict:
        """Images (uint8 H x W x 3) of one env's state by camera name; host-side, not jittable.
        ``segmentation``: instead, each pixel's (object id, object type) as MuJoCo's segmentation
        rendering gives them (int32 H x W x 2; type mjOBJ_GEOM for geoms)."""
        m = self.model
        if self._renderer is None:
            select_gl()
            self._renderer = mujoco.Renderer(m, self.size, self.size)
            # Free the GL context while its library is still loaded: left to interpreter teardown,
            # OSMesa's destructor runs after the module is gone and prints a traceback.
            atexit.register(self.close)
            self._data = mujoco.MjData(m)
        md = self._data
        md.qpos[:] = np.asarray(data.qpos)
        if m.nmocap:  # bodies a task places per episode (e.g. a drawn rack)
            md.mocap_pos[:] = np.asarray(data.mocap_pos)
            md.mocap_quat[:] = np.asarray(data.mocap_quat)
        mujoco.mj_forward(m, md)
        out = {}
        if segmentation:
            self._renderer.enable_segmentation_rendering()
        try:
            for c in cameras or self.cameras:
                self._renderer.update_scene(md, camera=c)
                out[c] = self._renderer.render().copy()
        finally:
            if segmentation:
                self._renderer.disable_segmentation_rendering()
        return out

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def body_shares(model: mujoco.MjModel, seg: np.ndarray) -> dict[str, float]:
    """Share of a segmentation frame (``Renderer(.., segmentation=True)``) covered by each body's
    geoms, by body name (the world's geoms, table and floor, under "world")."""
    geom = seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM
    ids, counts = np.unique(seg[..., 0][geom], return_counts=True)
    out: dict[str, float] = {}
    for g, n in zip(ids, counts):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[g])) or "world"
        out[name] = out.get(name, 0.0) + float(n) / seg[..., 0].size
    return out


_Frame = dataclasses.make_dataclass("Frame", ["qpos", "mocap_pos", "mocap_quat"])


def stacked_images(renderer: Renderer, data) -> np.ndarray:
    """(cameras, H, W, 3) uint8 of one state, in camera order, rendered here on the host."""
    imgs = renderer(data)
    return np.stack([imgs[c] for c in renderer.cameras])


def camera_images(renderer: Renderer, d):
    """obs["images"]: (cameras, H, W, 3) uint8 of an mjx.Data, in camera order, rendered on the host."""
    shape = jax.ShapeDtypeStruct((len(renderer.cameras), renderer.size, renderer.size, 3), jnp.uint8)

    def host(qpos, mocap_pos, mocap_quat):
        return stacked_images(renderer, _Frame(qpos, mocap_pos, mocap_quat))

    return jax.pure_callback(host, shape, d.qpos, d.mocap_pos, d.mocap_quat, vmap_method="sequential")


def with_images(renderer: Renderer, s: State) -> State:
    """``s`` with obs["images"] (a host callback: usable inside jit and vmap)."""
    return s.replace(obs={**s.obs, "images": camera_images(renderer, s.data)})


def with_host_images(renderer: Renderer, s: State) -> State:
    """``s`` with obs["images"] rendered here on the host (what the callback in ``with_images`` renders)."""
    return s.replace(obs={**s.obs, "images": jnp.asarray(stacked_images(renderer, s.data))})


def _strip_images(x):
    if isinstance(x, State) and "images" in x.obs:
        return x.replace(obs={k: v for k, v in x.obs.items() if k != "images"})
    return x


def rendered(renderer: Renderer, plain, traced):
    """``plain`` (a compiled reset or step without cameras) followed by the images rendered on the
    host; inside a trace, ``traced`` (the env's own reset or step, a host callback rendering in it).
    ``.physics`` is ``plain``."""

    @functools.wraps(traced)
    def call(*args):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(args)):
            return traced(*args)
        return with_host_images(renderer, plain(*map(_strip_images, args)))

    call.physics = plain
    return call
