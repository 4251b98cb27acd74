"""The blocking client: one gRPC channel, numpy in and out, typed errors, retries on UNAVAILABLE.

A training worker calls the reward server from inside its environment step, so the client is
small and synchronous; it is thread-safe (one channel shared by every thread), and the asyncio
twin in `reward_client.aio` has the same methods for event-loop code. What the two share
(arguments, channel, requests, responses, errors, retry decisions) lives in `core` and
`messages`; this module only waits.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, TypeVar

import grpc

from . import messages
from ._proto import reward_pb2 as pb
from .core import READY_POLL, ClientCore, Compression
from .errors import Unavailable
from .frames import Frames
from .messages import Call, Embeddings, Similarities, Templates, Trajectory, TrajectoryScores

__all__ = ["Compression", "RewardClient"]

R = TypeVar("R")


class RewardClient(ClientCore):
    """Blocking client of reward.v1.RewardService (thread-safe); use it as a context manager.

    RewardClient(target, timeout=30.0, compression=None, retry=Retry(), max_message_bytes=64 MiB,
    options=(), api_key=None, tls=None, root_certificates=None, client_certificate=None,
    client_key=None); see `ClientCore` for what each argument means.
    """

    _grpc = grpc

    def embed(
        self, images: Frames | None = None, texts: Sequence[str] | str | None = None
    ) -> Embeddings:
        """L2-normalised embeddings of frames and texts (texts verbatim), as float32 arrays."""
        return self._run(messages.embed_call(images, texts))

    def similarity(
        self,
        frames: Frames,
        text: str | None = None,
        templates: Templates = None,
        baseline: str | None = None,
        alpha: float = 0.0,
        low: float | None = None,
        high: float | None = None,
        *,
        texts: Sequence[str] | None = None,
    ) -> Similarities:
        """Cosine similarity of each frame to its goal, and its reward (see SimilarityRequest).

        The goal is `text`, one for every frame, or `texts`, one per frame in frame order (a
        multi-task batch: each env its own instruction, in one call); exactly one of the two.
        `templates`, `low`/`high` and the `baseline` apply to every goal, so each frame scores
        as it would in a call of its own goal. Raises InvalidArgument, before sending, for both
        goals or neither and for `texts` not one string per frame.
        """
        return self._run(
            messages.similarity_call(frames, text, templates, baseline, alpha, low, high, texts)
        )

    def score_trajectory(
        self, trajectories: Sequence[Trajectory], head: str = "", num_frames: int | None = None
    ) -> TrajectoryScores:
        """Rewards of (frames, instruction) trajectories from the reward head `head`.

        The server samples `num_frames` frames uniformly from each trajectory (first and last
        always in): None (the default) takes the head's own number (`info().heads[i].num_frames`),
        0 takes every frame, n > 0 takes n (repeating frames of shorter trajectories). The sampled
        frames' embeddings are pooled and fed with the instruction's to the head. An empty `head`
        picks the server's only head. Raises NotFound for a head the server does not serve,
        InvalidArgument naming the trajectory for bad input (and naming num_frames, before
        sending, for a negative or non-integer one), and NotSupportedByServer when the server
        predates the RPC.
        """
        return self._run(messages.trajectory_call(trajectories, head, num_frames))

    def info(self) -> pb.InfoResponse:
        """What the server runs: model, embedding size, limits, fingerprint, and `heads`
        (one `HeadInfo` per reward head: name, num_frames, reward_mean, reward_std, ...)."""
        return self._run(messages.info_call())

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Blocks until the channel connects to a server, or raises Unavailable after `timeout`
        (TlsError as soon as a TLS channel's handshake fails)."""
        deadline = time.monotonic() + timeout
        ready = grpc.channel_ready_future(self._channel)
        while True:
            remaining = deadline - time.monotonic()
            try:
                ready.result(timeout=max(min(remaining, READY_POLL if self.tls else remaining), 0))
                return
            except grpc.FutureTimeoutError:
                pass
            if self.tls:
                try:
                    self._probe()(b"", timeout=max(min(remaining, 5.0), 0.1))
                    return
                except grpc.RpcError as failure:
                    self._raise_tls_failure(failure)
            if time.monotonic() >= deadline:
                raise Unavailable(f"no server at {self.target} within {timeout} s")

    def close(self) -> None:
        """Closes the channel; calls in flight are cancelled."""
        self._channel.close()

    def __enter__(self) -> RewardClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self, call: Call[R]) -> R:
        """Makes `call`, sleeping between retried attempts (see ClientCore._backoff)."""
        method = self._method(call)
        delays = self.retry.delays()
        while True:
            try:
                response: Any = method(call.request, timeout=self.timeout, metadata=self._metadata)
            except grpc.RpcError as failure:
                time.sleep(self._backoff(failure, call, delays))
                continue
            return call.parse(response)
