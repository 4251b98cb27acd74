"""Test helpers: the server under test, frames, a minimal PNG encoder, and the server's math.

The binary comes from REWARD_SERVER_BIN (the Makefile passes the debug build) or, failing that,
target/debug/reward-server, and runs the repository's tiny-clip with one intra-op thread; the
trajectory tests run snake-clip with its shipped reward head instead (a head only fits the CLIP it
was trained on).
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from reward_client.testing import LocalServer, repo_root

REPO = repo_root(__file__)
MODEL = REPO / "models" / "tiny-clip"
SNAKE_MODEL = "models/snake-clip"
"""The Snake CLIP, relative to the repository root (the server's working directory)."""
HEAD_NAME = "synth"
HEAD_PATH = "models/snake-clip/heads/synth/head.safetensors"
"""snake-clip's shipped trajectory reward head, trained by `reward-head train`."""


def server_binary() -> Path:
    """The reward-server binary under test."""
    path = Path(os.environ.get("REWARD_SERVER_BIN", REPO / "target" / "debug" / "reward-server"))
    if not path.is_absolute():
        path = REPO / path
    if not path.is_file():
        pytest.fail(f"{path} is missing: build it with `cargo build --bin reward-server`")
    return path


def start_server(*args: str, listen: str = "127.0.0.1:0") -> LocalServer:
    """A started LocalServer on tiny-clip with one intra-op thread and `args`."""
    return LocalServer(
        server_binary(), MODEL, args=["--threads", "1", *args], listen=listen, cwd=REPO
    ).start()


def start_head_server(*args: str) -> LocalServer:
    """A started LocalServer on snake-clip serving its head as HEAD_NAME, with `args`."""
    head = ["--head", f"{HEAD_NAME}={HEAD_PATH}"]
    return LocalServer(
        server_binary(), SNAKE_MODEL, args=["--threads", "1", *head, *args], cwd=REPO
    ).start()


LEARNED_PROMPT_FORMAT = "reward-server learned prompt v1"
"""The `format` metadata of the learned-prompt files the server reads."""


def write_learned_prompt(
    path: Path,
    embedding: np.ndarray,
    context: np.ndarray,
    goal: str,
    references: int,
    clip_fingerprint: str,
) -> Path:
    """A learned-prompt file as tools/tune_prompt.py writes it (safetensors): F32 tensors
    `embedding` [D] and `context` [M, W], and string metadata format, goal, m, k and
    clip_fingerprint (the served model's `Info.model_fingerprint`)."""
    tensors = {
        "embedding": np.ascontiguousarray(embedding, dtype="<f4"),
        "context": np.ascontiguousarray(context, dtype="<f4"),
    }
    header: dict[str, Any] = {
        "__metadata__": {
            "format": LEARNED_PROMPT_FORMAT,
            "goal": goal,
            "m": str(tensors["context"].shape[0]),
            "k": str(references),
            "clip_fingerprint": clip_fingerprint,
        }
    }
    data, offset = b"", 0
    for name, array in tensors.items():
        raw = array.tobytes()
        header[name] = {
            "dtype": "F32",
            "shape": list(array.shape),
            "data_offsets": [offset, offset + len(raw)],
        }
        data, offset = data + raw, offset + len(raw)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    path.write_bytes(struct.pack("<Q", len(text)) + text + data)
    return path


LEARNED_PROMPTS = {
    "red_W": ("a red snake shaped as the letter W", 2, 8),
    "blue_circle": ("a blue snake curled into a circle", 4, 6),
}
"""The learned prompts the prompt server serves: name -> (goal, M context vectors, K references)."""


@dataclass(frozen=True)
class PromptServer:
    """A tiny-clip server started with `--prompt NAME=PATH` for each of LEARNED_PROMPTS."""

    server: LocalServer
    vectors: dict[str, np.ndarray]
    """The `embedding` stored in each file, as written (not normalised)."""
    paths: dict[str, Path]
    """Each prompt's file."""


def start_prompt_server(directory: Path, fingerprint: str) -> PromptServer:
    """Writes LEARNED_PROMPTS for tiny-clip (random vectors of norm about 5, fingerprint
    `fingerprint`) into `directory` and starts a server with them."""
    rng = np.random.default_rng(13)
    vectors, paths, args = {}, {}, []
    for name, (goal, m, k) in LEARNED_PROMPTS.items():
        vectors[name] = rng.normal(size=32).astype(np.float32)
        context = rng.normal(size=(m, 32)).astype(np.float32)
        paths[name] = write_learned_prompt(
            directory / f"{name}.safetensors", vectors[name], context, goal, k, fingerprint
        )
        args += ["--prompt", f"{name}={paths[name]}"]
    return PromptServer(start_server(*args), vectors, paths)


def cartpole(width: int = 150, height: int = 100) -> gym.Env[Any, Any]:
    """CartPole-v1 rendering rgb_array frames of width x height (600 x 400 by default in
    gymnasium; smaller frames keep the debug server's resizing, and so the tests, fast)."""
    env = gym.make("CartPole-v1", render_mode="rgb_array")
    unwrapped: Any = env.unwrapped
    unwrapped.screen_width, unwrapped.screen_height = width, height
    return env


def render(env: gym.Env[Any, Any]) -> np.ndarray:
    """The env's rgb_array frame (gymnasium types render() as any of its render modes' results)."""
    frame = env.render()
    assert isinstance(frame, np.ndarray), f"render() gave {type(frame).__name__}, not a frame"
    return frame


def snake_frames(color: tuple[int, int, int], n: int = 8) -> np.ndarray:
    """n identical 64x64 frames of a straight snake of `color` on the Snake world's white."""
    frame = np.full((64, 64, 3), 255, dtype=np.uint8)
    frame[28:36, 10:54] = color
    return np.stack([frame] * n)


def frames(n: int, height: int = 64, width: int = 48, seed: int = 0) -> np.ndarray:
    """n random uint8 RGB frames of shape (n, height, width, 3)."""
    return np.random.default_rng(seed).integers(0, 256, (n, height, width, 3), dtype=np.uint8)


def png(frame: np.ndarray) -> bytes:
    """frame (H, W, 3) uint8 as PNG file bytes (8-bit RGB, no filtering)."""
    height, width, _ = frame.shape
    raw = b"".join(b"\x00" + frame[y].tobytes() for y in range(height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )


def normalize(v: np.ndarray) -> np.ndarray:
    """v / |v| along the last axis."""
    unit: np.ndarray = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return unit


def vlm_rm_reward(
    x: np.ndarray, goal: np.ndarray, baseline: np.ndarray, alpha: float
) -> np.ndarray:
    """1 - 0.5 |(x - g) P|^2 with P = alpha d d^T / |d|^2 + (1 - alpha) I, d = g - b."""
    d = goal - baseline
    p = alpha * np.outer(d, d) / (d @ d) + (1 - alpha) * np.eye(len(d))
    reward: np.ndarray = 1 - 0.5 * np.sum(((x - goal) @ p) ** 2, axis=-1)
    return reward
