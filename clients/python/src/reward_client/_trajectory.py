"""Which frames of an episode to send for a trajectory reward, kept in bounded memory.

The RoboReward head sees N frames taken uniformly from a trajectory of T frames, at indices
round(i * (T - 1) / (N - 1)), so the first and last frame are always in and frames repeat when
T < N. T is only known when the episode ends, and keeping every 600x400 frame of a 500-step
episode would hold 360 MB, so FrameBuffer keeps frames at a stride that doubles whenever it is
full (plus always the latest frame) and picks, at the end, the kept frame nearest to each ideal
index. Episodes up to `capacity` frames are sampled exactly.
"""

from __future__ import annotations

import math

import numpy as np


def uniform_indices(length: int, n: int) -> list[int]:
    """The n frame indices of a length-frame trajectory, first and last included (round half up)."""
    if length < 1 or n < 1:
        raise ValueError(f"need length >= 1 and n >= 1, got length={length}, n={n}")
    if n == 1:
        return [length - 1]
    return [math.floor(i * (length - 1) / (n - 1) + 0.5) for i in range(n)]


class FrameBuffer:
    """An episode's frames at a doubling stride, at most `capacity` of them plus the latest."""

    def __init__(self, capacity: int = 64) -> None:
        if capacity < 2:
            raise ValueError(f"capacity must be at least 2, got {capacity}")
        self.capacity = capacity
        self.clear()

    def clear(self) -> None:
        """Forgets every frame (call it at episode start)."""
        self._kept: list[tuple[int, np.ndarray]] = []
        self._latest: tuple[int, np.ndarray] | None = None
        self._stride = 1
        self.length = 0

    def push(self, frame: np.ndarray) -> None:
        """Adds the next frame of the episode."""
        step = self.length
        self.length += 1
        self._latest = (step, frame)
        if step % self._stride != 0:
            return
        self._kept.append((step, frame))
        if len(self._kept) > self.capacity:
            self._stride *= 2
            self._kept = [(s, f) for s, f in self._kept if s % self._stride == 0]

    @property
    def steps(self) -> list[int]:
        """The episode indices of the frames held, in order."""
        held = [s for s, _ in self._kept]
        if self._latest is not None and (not held or held[-1] != self._latest[0]):
            held.append(self._latest[0])
        return held

    def _held(self) -> dict[int, np.ndarray]:
        if self.length == 0:
            raise ValueError("no frames buffered")
        held = dict(self._kept)
        assert self._latest is not None
        held[self._latest[0]] = self._latest[1]
        return held

    def held(self) -> tuple[list[int], list[np.ndarray]]:
        """The indices and frames of everything held (every frame of episodes up to `capacity`)."""
        held = self._held()
        steps = sorted(held)
        return steps, [held[s] for s in steps]

    def select(self, n: int) -> tuple[list[int], list[np.ndarray]]:
        """The indices and frames nearest to uniform_indices(length, n)."""
        held = self._held()
        steps = sorted(held)
        chosen = [
            min(steps, key=lambda s: (abs(s - target), s))
            for target in uniform_indices(self.length, n)
        ]
        return chosen, [held[s] for s in chosen]
