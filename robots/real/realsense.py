"""Cameras through pyrealsense2 (``pip install -e '.[realsense]'``): the simulator's image keys.

``RealSenseCamera(serial)`` streams RGB8 colour frames; ``frame()`` returns the newest one
centre-cropped to a square and resized (area averaging where the size divides, nearest pixel
otherwise) to the model's image size, uint8 ``[S, S, 3]``, as ``envs/render.py`` renders a
camera. ``observe(cameras)`` gives the observation map ``{"images/<camera>": frame}`` that
``stream/serve.py`` reads, the camera names being the scene's (``wrist_cam``, ``external``, ...).
"""

from __future__ import annotations

import importlib

import numpy as np

__all__ = ["RealSenseCamera", "square_resize", "observe", "list_serials"]


def _rs():
    try:
        return importlib.import_module("pyrealsense2")
    except ImportError as e:
        raise ImportError("the cameras need pyrealsense2: pip install -e '.[realsense]'") from e


def list_serials() -> list[str]:
    rs = _rs()
    return [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]


def square_resize(img: np.ndarray, size: int) -> np.ndarray:
    """uint8 [H, W, 3] -> [size, size, 3]: the centred square crop, resized."""
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
        raise ValueError(f"a colour frame is uint8 [H, W, 3], got {img.dtype} {list(img.shape)}")
    h, w, _ = img.shape
    s = min(h, w)
    top, left = (h - s) // 2, (w - s) // 2
    sq = img[top : top + s, left : left + s]
    if s % size == 0:
        k = s // size
        return sq.reshape(size, k, size, k, 3).mean(axis=(1, 3)).round().astype(np.uint8)
    idx = ((np.arange(size) + 0.5) * s / size).astype(int)
    return sq[idx][:, idx]


class RealSenseCamera:
    def __init__(self, serial: str, image_size: int, *, width: int = 640, height: int = 480, fps: int = 30):
        self.serial, self.image_size = str(serial), int(image_size)
        self.rs = _rs()
        self.pipeline = self.rs.pipeline()
        cfg = self.rs.config()
        cfg.enable_device(self.serial)
        cfg.enable_stream(self.rs.stream.color, int(width), int(height), self.rs.format.rgb8, int(fps))
        self.pipeline.start(cfg)

    def frame(self, timeout_ms: int = 1000) -> np.ndarray:
        ok, frames = self.pipeline.try_wait_for_frames(timeout_ms)
        color = frames.get_color_frame() if ok else None
        if not color:
            raise TimeoutError(f"camera {self.serial}: no colour frame within {timeout_ms} ms")
        return square_resize(np.asanyarray(color.get_data()), self.image_size)

    def close(self) -> None:
        self.pipeline.stop()


def observe(cameras: dict) -> dict:
    """``{"images/<name>": frame}`` of every camera (``{name: RealSenseCamera}``)."""
    return {f"images/{name}": cam.frame() for name, cam in cameras.items()}
