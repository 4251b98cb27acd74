"""The asyncio twin of RewardClient: the same methods as coroutines, on a grpc.aio channel.

Vectorised or event-loop trainers keep many requests in flight from one thread; the server
batches concurrent requests into one ONNX run, so `asyncio.gather` over sub-environments is the
cheapest way to fill its batches. Arguments, requests, results, errors and retries are the
blocking client's (`_core` and `_messages`); this module only awaits.
Create it inside the event loop that uses it.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import grpc
import grpc.aio
import numpy as np

from . import _messages as messages
from ._core import ClientCore, ReadyWait
from ._frames import Frames
from ._messages import (
    Call,
    Embeddings,
    GoalVector,
    ServerInfo,
    Similarities,
    Templates,
    Trajectory,
    TrajectoryScores,
)

__all__ = ["AsyncRewardClient"]

R = TypeVar("R")


class AsyncRewardClient(ClientCore):
    """asyncio client of reward.v1.RewardService; use it with `async with`.

    Takes RewardClient's arguments (see RewardClient); every call is a coroutine with the
    blocking client's arguments, results and errors.
    """

    _grpc: ClassVar[Any] = grpc.aio

    async def embed(
        self, images: Frames | None = None, texts: Sequence[str] | str | None = None
    ) -> Embeddings:
        """L2-normalised embeddings of frames and texts (see RewardClient.embed)."""
        return await self._run(messages.embed_call(images, texts))

    async def similarity(
        self,
        frames: Frames,
        text: str | Sequence[str] | None = None,
        templates: Templates = None,
        baseline: str | None = None,
        alpha: float = 0.0,
        low: float | None = None,
        high: float | None = None,
        *,
        texts: Sequence[str] | None = None,
        prompt: str | None = None,
        goal_embedding: GoalVector | None = None,
    ) -> Similarities:
        """Cosine similarity of each frame to its goal, exactly one of `text` (one for every
        frame), `texts` (one per frame), `prompt` (a learned prompt by name) and
        `goal_embedding` (a goal vector), and its reward (see RewardClient.similarity)."""
        return await self._run(
            messages.similarity_call(
                frames, text, templates, baseline, alpha, low, high, texts, prompt, goal_embedding
            )
        )

    async def image_goal(self, images: Frames) -> np.ndarray:
        """An image goal, "look like this picture": the normalised mean of the images'
        embeddings, float32 (D,), for `goal_embedding=` (see RewardClient.image_goal)."""
        return await self._run(messages.image_goal_call(images))

    async def score_trajectory(
        self, trajectories: Sequence[Trajectory], head: str = "", num_frames: int | None = None
    ) -> TrajectoryScores:
        """Rewards of (frames, instruction) trajectories from the reward head `head`; num_frames
        None is the head's own N, 0 every frame, n > 0 n frames (see RewardClient.score_trajectory
        for the sampling and the errors)."""
        return await self._run(messages.trajectory_call(trajectories, head, num_frames))

    async def info(self) -> ServerInfo:
        """What the server runs, as a ServerInfo: model, embedding size, limits, device,
        fingerprint, `heads` and `prompts` (see RewardClient.info)."""
        return await self._run(messages.info_call())

    async def wait_ready(self, timeout: float = 30.0) -> None:
        """Waits until the server's grpc.health.v1 check answers SERVING, or raises Unavailable
        after `timeout` s; TlsError and Unimplemented at once (see RewardClient.wait_ready)."""
        loop = asyncio.get_running_loop()
        wait = ReadyWait(self, timeout, loop.time())
        check = self._health_check()
        while True:
            attempt = wait.attempt_timeout(loop.time())
            try:
                if wait.answered(await check(b"", timeout=attempt, metadata=self._health_metadata)):
                    return
            except grpc.RpcError as failure:
                wait.failed(failure)
            await asyncio.sleep(wait.pause(loop.time()))

    async def close(self) -> None:
        """Closes the channel; calls in flight are cancelled."""
        await self._channel.close()

    async def __aenter__(self) -> AsyncRewardClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _run(self, call: Call[R]) -> R:
        """Makes `call`, sleeping between retried attempts (see _core.Attempts)."""
        method = self._method(call)
        loop = asyncio.get_running_loop()
        attempts = self._attempts(call, loop.time())
        while True:
            try:
                response: Any = await method(
                    call.request, timeout=attempts.timeout(loop.time()), metadata=self._metadata
                )
            except grpc.RpcError as failure:
                await asyncio.sleep(attempts.failed(failure, loop.time()))
                continue
            return call.parse(response)
