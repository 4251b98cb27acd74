"""The blocking client: one gRPC channel, numpy in and out, typed errors, retries on UNAVAILABLE.

A training worker calls the reward server from inside its environment step, so the client is
small and synchronous; it is thread-safe (one channel shared by every thread), and the asyncio
twin in `reward_client.aio` has the same methods for event-loop code.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from typing import Any, Callable, Union

import grpc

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
from .errors import NotSupportedByServer, Unavailable, Unimplemented, from_rpc_error
from .frames import Frames
from .messages import Embeddings, Similarities, Templates, Trajectory, TrajectoryScores

Compression = Union[str, grpc.Compression, None]
"""None (no compression), "gzip", "deflate" or a grpc.Compression."""


class RewardClient:
    """Blocking client of reward.v1.RewardService (thread-safe); use it as a context manager."""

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
        self._channel = grpc.insecure_channel(
            self.target,
            options=channel_options(retry, max_message_bytes, self.target) + list(options),
            compression=to_compression(compression),
        )
        self._stub = pb_grpc.RewardServiceStub(self._channel)

    def embed(
        self, images: Frames | None = None, texts: Sequence[str] | str | None = None
    ) -> Embeddings:
        """L2-normalised embeddings of frames and texts (texts verbatim), as float32 arrays."""
        response = self._call("Embed", messages.embed_request(images, texts))
        return messages.parse_embed(response)

    def similarity(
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
        return messages.parse_similarity(self._call("Similarity", request))

    def score_trajectory(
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
            return messages.parse_trajectory(self._call("ScoreTrajectory", request))
        except Unimplemented as e:
            raise NotSupportedByServer(e.message, rpc="ScoreTrajectory") from e

    def info(self) -> pb.InfoResponse:
        """What the server runs: model, embedding size, limits, fingerprint, and `heads`
        (one `HeadInfo` per reward head: name, num_frames, reward_mean, reward_std, ...)."""
        return self._call("Info", pb.InfoRequest())

    def supports(self, rpc: str) -> bool:
        """Whether these stubs have `rpc` (e.g. "ScoreTrajectory"); the server may still lack it."""
        return callable(getattr(self._stub, rpc, None))

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Blocks until the channel connects to a server, or raises Unavailable after `timeout`."""
        try:
            grpc.channel_ready_future(self._channel).result(timeout=timeout)
        except grpc.FutureTimeoutError:
            raise Unavailable(f"no server at {self.target} within {timeout} s") from None

    def close(self) -> None:
        """Closes the channel; calls in flight are cancelled."""
        self._channel.close()

    def __enter__(self) -> RewardClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _call(self, rpc: str, request: Any) -> Any:
        method: Callable[..., Any] | None = getattr(self._stub, rpc, None)
        if method is None:
            raise NotSupportedByServer(f"these stubs have no {rpc} RPC", rpc=rpc)
        delays = self.retry.delays()
        while True:
            try:
                return method(request, timeout=self.timeout, metadata=self._metadata)
            except grpc.RpcError as e:
                if e.code() == grpc.StatusCode.UNAVAILABLE:
                    delay = next(delays, None)
                    if delay is not None:
                        time.sleep(delay)
                        continue
                raise from_rpc_error(e, rpc) from None
