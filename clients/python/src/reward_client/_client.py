"""The blocking client: one gRPC channel, numpy in and out, typed errors, bounded retries.

A training worker calls the reward server from inside its environment step, so the client is
small and synchronous; it is thread-safe (one channel shared by every thread), and the asyncio
twin in `reward_client.aio` has the same methods for event-loop code. What the two share
(arguments, channel, requests, responses, errors, retry decisions) lives in `_core` and
`_messages`; this module only waits.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import grpc
import numpy as np

from . import _messages as messages
from ._core import ClientCore, Compression, ReadyWait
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

__all__ = ["Compression", "RewardClient"]

R = TypeVar("R")


class RewardClient(ClientCore):
    """Blocking client of reward.v1.RewardService (thread-safe); use it as a context manager.

    RewardClient(target, timeout=30.0, compression=None, retry=Retry(), max_message_bytes=64 MiB,
    options=(), api_key=None, tls=None, root_certificates=None, client_certificate=None,
    client_key=None, tenant=None); see `RewardClient.__init__` for what each argument means.
    """

    _grpc: ClassVar[Any] = grpc

    def embed(
        self, images: Frames | None = None, texts: Sequence[str] | str | None = None
    ) -> Embeddings:
        """L2-normalised embeddings of frames and texts (texts verbatim), as float32 arrays."""
        return self._run(messages.embed_call(images, texts))

    def similarity(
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
        """Cosine similarity of each frame to its goal, and its reward (see SimilarityRequest).

        The goal is exactly one of:
        - `text`, one for every frame;
        - `texts`, one per frame in frame order (a multi-task batch: each env its own
          instruction, in one call);
        - `prompt`, the name of a learned prompt the server serves (`--prompt NAME=PATH`,
          listed in `info().prompts`);
        - `goal_embedding`, a goal vector of the model's embedding size (a 1-D numpy array or
          sequence of floats, normalised by the server), e.g. `image_goal(reference_pictures)`.

        `templates` apply to text goals and to the `baseline` only (a learned prompt or a goal
        vector is already an embedding); `low`/`high` scaling and the baseline apply to every
        goal, so each frame scores as it would in a call of its own goal. Raises
        InvalidArgument, before sending, for several goals or none, `texts` not one string per
        frame, an empty `prompt`, or a `goal_embedding` that is not a non-empty 1-D vector of
        finite floats; the server raises NotFound (with the loaded names) for a learned prompt it
        does not serve and InvalidArgument for a goal vector of the wrong size or all zeros.
        """
        return self._run(
            messages.similarity_call(
                frames, text, templates, baseline, alpha, low, high, texts, prompt, goal_embedding
            )
        )

    def image_goal(self, images: Frames) -> np.ndarray:
        """An image goal, "look like this picture": the normalised mean of the images'
        embeddings (one Embed call), float32 (D,).

        This is the goal vector g of a VLM-RM reward taken from reference pictures instead of a
        text: pass it as `similarity(frames, goal_embedding=goal)` (or a gym wrapper's
        `goal_embedding=`). Raises InvalidArgument for no images (before sending) and for
        images whose embeddings cancel out; more images than `info().max_images_per_request`
        are the server's InvalidArgument.
        """
        return self._run(messages.image_goal_call(images))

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

    def info(self) -> ServerInfo:
        """What the server runs, as a ServerInfo (the proto's InfoResponse fields, by the same
        names): model path, embedding size, image size, tower limits (`vision`, `text`:
        TowerInfo), version, device, request limits, model fingerprint, `heads` (one HeadInfo per
        reward head: name, num_frames, reward_mean, reward_std, ...) and `prompts` (one
        PromptInfo per learned prompt: name, path, goal, context_vectors, references, sha256)."""
        return self._run(messages.info_call())

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Blocks until the server's grpc.health.v1 check answers SERVING, checking every
        READY_POLL s, or raises Unavailable after `timeout` s, naming what it saw last (nothing
        listening, NOT_SERVING). Raises at once what waiting cannot mend: TlsError when a TLS
        handshake fails, Unimplemented for a server without grpc.health.v1 (not a reward-server).
        """
        wait = ReadyWait(self, timeout, time.monotonic())
        check = self._health_check()
        while True:
            attempt = wait.attempt_timeout(time.monotonic())
            try:
                if wait.answered(check(b"", timeout=attempt, metadata=self._health_metadata)):
                    return
            except grpc.RpcError as failure:
                wait.failed(failure)
            time.sleep(wait.pause(time.monotonic()))

    def close(self) -> None:
        """Closes the channel; calls in flight are cancelled."""
        self._channel.close()

    def __enter__(self) -> RewardClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self, call: Call[R]) -> R:
        """Makes `call`, sleeping between retried attempts (see _core.Attempts)."""
        method = self._method(call)
        attempts = self._attempts(call, time.monotonic())
        while True:
            try:
                response: Any = method(
                    call.request,
                    timeout=attempts.timeout(time.monotonic()),
                    metadata=self._metadata,
                )
            except grpc.RpcError as failure:
                time.sleep(attempts.failed(failure, time.monotonic()))
                continue
            return call.parse(response)
