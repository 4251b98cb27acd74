"""The asyncio twin of RewardClient: the same methods as coroutines, on a grpc.aio channel.

Vectorised or event-loop trainers keep many requests in flight from one thread; the server
batches concurrent requests into one ONNX run, so `asyncio.gather` over sub-environments is the
cheapest way to fill its batches. Requests, results, errors and retries are the blocking
client's (see `reward_client.messages` and `reward_client.channel`). Create it inside the event
loop that uses it.
"""

from __future__ import annotations

import os

import asyncio
from collections.abc import Sequence
from typing import Any, Callable

import grpc
import grpc.aio

from . import messages
from ._proto import reward_pb2 as pb
from ._proto import reward_pb2_grpc as pb_grpc
from .channel import (
    DEFAULT_MAX_MESSAGE_BYTES,
    DEFAULT_RETRY,
    Retry,
    Target,
    channel_options,
    channel_target,
    to_compression,
)
from .client import Compression
from .errors import NotSupportedByServer, Unavailable, Unimplemented, from_rpc_error
from .frames import Frames
from .messages import Embeddings, Similarities, Templates, Trajectory, TrajectoryScores


class AsyncRewardClient:
    """asyncio client of reward.v1.RewardService; use it with `async with`."""

    def __init__(
        self,
        target: Target,
        timeout: float | None = 30.0,
        compression: Compression = None,
        retry: Retry = DEFAULT_RETRY,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        options: Sequence[tuple[str, Any]] = (),
        api_key: str | None = None,
    ) -> None:
        self.target = channel_target(target)
        # Sent as `authorization: Bearer <key>` on every call (servers run with --api-key-file);
        # REWARD_API_KEY when not given.
        api_key = api_key or os.environ.get("REWARD_API_KEY") or None
        self._metadata = (("authorization", f"Bearer {api_key}"),) if api_key else None
        self.timeout = timeout
        self.retry = retry
        self._channel = grpc.aio.insecure_channel(
            self.target,
            options=channel_options(retry, max_message_bytes, self.target) + list(options),
            compression=to_compression(compression),
        )
        self._stub = pb_grpc.RewardServiceStub(self._channel)

    async def embed(
        self, images: Frames | None = None, texts: Sequence[str] | str | None = None
    ) -> Embeddings:
        """L2-normalised embeddings of frames and texts (texts verbatim), as float32 arrays."""
        response = await self._call("Embed", messages.embed_request(images, texts))
        return messages.parse_embed(response)

    async def similarity(
        self,
        frames: Frames,
        text: str,
        templates: Templates = None,
        baseline: str | None = None,
        alpha: float = 0.0,
        low: float | None = None,
        high: float | None = None,
    ) -> Similarities:
        """Cosine similarity of each frame to `text` and its reward (see SimilarityRequest)."""
        request = messages.similarity_request(frames, text, templates, baseline, alpha, low, high)
        return messages.parse_similarity(await self._call("Similarity", request))

    async def score_trajectory(
        self, trajectories: Sequence[Trajectory], head: str = "", num_frames: int = 0
    ) -> TrajectoryScores:
        """Rewards of (frames, instruction) trajectories from the reward head `head`.

        The server samples `num_frames` frames uniformly from each trajectory (first and last
        always in; 0 = the head's own number, see `info().heads`), pools their embeddings and
        feeds them with the instruction's to the head. An empty `head` picks the server's only
        head. Raises NotFound for a head the server does not serve, InvalidArgument naming the
        trajectory for bad input, and NotSupportedByServer when the server predates the RPC.
        """
        request = messages.trajectory_request(trajectories, head, num_frames)
        try:
            return messages.parse_trajectory(await self._call("ScoreTrajectory", request))
        except Unimplemented as e:
            raise NotSupportedByServer(e.message, rpc="ScoreTrajectory") from e

    async def info(self) -> pb.InfoResponse:
        """What the server runs: model, embedding size, limits, fingerprint, and `heads`
        (one `HeadInfo` per reward head: name, num_frames, reward_mean, reward_std, ...)."""
        return await self._call("Info", pb.InfoRequest())

    def supports(self, rpc: str) -> bool:
        """Whether these stubs have `rpc` (e.g. "ScoreTrajectory"); the server may still lack it."""
        return callable(getattr(self._stub, rpc, None))

    async def wait_ready(self, timeout: float = 30.0) -> None:
        """Waits until the channel connects to a server, or raises Unavailable after `timeout`."""
        try:
            await asyncio.wait_for(self._channel.channel_ready(), timeout)
        except asyncio.TimeoutError:
            raise Unavailable(f"no server at {self.target} within {timeout} s") from None

    async def close(self) -> None:
        """Closes the channel; calls in flight are cancelled."""
        await self._channel.close()

    async def __aenter__(self) -> AsyncRewardClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _call(self, rpc: str, request: Any) -> Any:
        method: Callable[..., Any] | None = getattr(self._stub, rpc, None)
        if method is None:
            raise NotSupportedByServer(f"these stubs have no {rpc} RPC", rpc=rpc)
        delays = self.retry.delays()
        while True:
            try:
                return await method(request, timeout=self.timeout, metadata=self._metadata)
            except grpc.RpcError as e:
                if e.code() == grpc.StatusCode.UNAVAILABLE:
                    delay = next(delays, None)
                    if delay is not None:
                        await asyncio.sleep(delay)
                        continue
                raise from_rpc_error(e, rpc) from None
