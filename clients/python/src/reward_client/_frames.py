"""Frames in: numpy uint8 RGB arrays (or encoded PNG/JPEG bytes) to reward.v1.Image messages.

Simulators render raw pixels, and the server resizes them itself, so frames travel as raw RGB:
no PNG round trip on either side (encoding a 600x400 frame costs more than the server's whole
preprocessing of it). Shapes and dtypes are checked here, before anything is sent, and a bad
frame raises InvalidArgument naming its index, like the server's own messages.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ._errors import InvalidArgument
from ._proto import reward_pb2 as pb

Frame = np.ndarray | bytes | bytearray | memoryview
"""One image: a uint8 (H, W, 3) RGB array, or PNG/JPEG file bytes."""

Frames = np.ndarray | Sequence[Frame]
"""Images: a uint8 (N, H, W, 3) or (H, W, 3) array, or a sequence of single frames."""


def _describe(array: np.ndarray) -> str:
    return f"{array.dtype} array of shape {tuple(array.shape)}"


def frame_to_image(frame: Frame, index: int = 0, field: str = "images") -> pb.Image:
    """One frame as an Image message: raw RGB for arrays, `encoded` for bytes.

    `field` names the request field in errors, e.g. "trajectories[2].frames".
    """
    if isinstance(frame, (bytes, bytearray, memoryview)):
        if len(frame) == 0:
            raise InvalidArgument(f"{field}[{index}]: encoded image is empty")
        return pb.Image(encoded=bytes(frame))
    array = np.asarray(frame)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
        raise InvalidArgument(
            f"{field}[{index}]: expected a uint8 RGB array of shape (H, W, 3), "
            f"got {_describe(array)}"
        )
    height, width, _ = array.shape
    if height == 0 or width == 0:
        raise InvalidArgument(f"{field}[{index}]: image is empty ({width}x{height})")
    rgb = np.ascontiguousarray(array).tobytes()
    return pb.Image(raw=pb.RawImage(width=width, height=height, rgb=rgb))


def to_images(frames: Frames | None, field: str = "images") -> list[pb.Image]:
    """Frames as Image messages, in order; None or an empty sequence gives no images.

    `field` names the request field in errors, e.g. "trajectories[2].frames".
    """
    if frames is None:
        return []
    if isinstance(frames, np.ndarray):
        if frames.ndim == 3:
            return [frame_to_image(frames, 0, field)]
        if frames.ndim == 4:
            return [frame_to_image(f, i, field) for i, f in enumerate(frames)]
        raise InvalidArgument(
            f"{field}: expected a uint8 array of shape (N, H, W, 3) or (H, W, 3), "
            f"got {_describe(frames)}"
        )
    if isinstance(frames, (bytes, bytearray, memoryview)):
        return [frame_to_image(frames, 0, field)]
    return [frame_to_image(f, i, field) for i, f in enumerate(frames)]
