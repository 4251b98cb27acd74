"""Requests out and results in, shared by the blocking and the asyncio client.

Both clients differ only in how they wait, so everything about the wire format lives here: the
proto messages are built from Python arguments, and responses become frozen dataclasses of numpy
arrays.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Union

import numpy as np

from ._proto import reward_pb2 as pb
from .errors import InvalidArgument, NotFound
from .frames import Frames, to_images

TEMPLATE_SETS: dict[str, Any] = {
    "none": pb.TEMPLATE_SET_NONE,
    "photo": pb.TEMPLATE_SET_PHOTO,
    "imagenet80": pb.TEMPLATE_SET_IMAGENET80,
}
"""Named template sets; pass a list of strings containing "{}" for custom templates."""

Templates = Union[str, Sequence[str], None]
"""None (the server's default: the text verbatim), a TEMPLATE_SETS name, or custom templates."""

Trajectory = tuple[Frames, str]
"""One trajectory: its frames in time order and its natural-language instruction (verbatim)."""


@dataclass(frozen=True)
class Embeddings:
    """L2-normalised embeddings: `images` is (N, D) and `texts` is (M, D), float32, in request order."""

    images: np.ndarray
    texts: np.ndarray


@dataclass(frozen=True)
class Similarities:
    """Per-frame cosine `similarities` and `rewards` (scaled, or VLM-RM with a baseline), float32 (N,)."""

    similarities: np.ndarray
    rewards: np.ndarray


@dataclass(frozen=True)
class TrajectoryScores:
    """Per-trajectory head outputs, float32 (T,) in request order: `rewards` on the training
    data's scale and `normalized`, the head's raw z-scored output
    (rewards = normalized * reward_std + reward_mean, with the head's `HeadInfo`)."""

    rewards: np.ndarray
    normalized: np.ndarray


def _floats(values: Any) -> np.ndarray:
    return np.asarray(list(values), dtype=np.float32)


def _matrix(embeddings: Sequence[Any]) -> np.ndarray:
    if len(embeddings) == 0:
        return np.zeros((0, 0), dtype=np.float32)
    return np.asarray([list(e.values) for e in embeddings], dtype=np.float32)


def embed_request(images: Frames | None, texts: Sequence[str] | str | None) -> pb.EmbedRequest:
    """An EmbedRequest for frames and texts (texts are embedded verbatim)."""
    if isinstance(texts, str):
        texts = [texts]
    return pb.EmbedRequest(images=to_images(images), texts=list(texts or []))


def parse_embed(response: pb.EmbedResponse) -> Embeddings:
    """Embeddings from an EmbedResponse."""
    return Embeddings(images=_matrix(response.images), texts=_matrix(response.texts))


def _set_templates(request: pb.SimilarityRequest, templates: Templates) -> None:
    if templates is None:
        return
    if isinstance(templates, str):
        try:
            request.templates = TEMPLATE_SETS[templates.lower()]
        except KeyError:
            names = ", ".join(TEMPLATE_SETS)
            raise InvalidArgument(
                f"templates: unknown template set {templates!r} (use one of {names}, "
                "or a list of custom templates containing '{{}}')"
            ) from None
        return
    request.templates = pb.TEMPLATE_SET_CUSTOM
    request.custom_templates.extend(list(templates))


def similarity_request(
    frames: Frames,
    text: str,
    templates: Templates = None,
    baseline: str | None = None,
    alpha: float = 0.0,
    low: float | None = None,
    high: float | None = None,
) -> pb.SimilarityRequest:
    """A SimilarityRequest; low/high default to the server's 0.2/0.4 when None."""
    request = pb.SimilarityRequest(images=to_images(frames), text=text)
    _set_templates(request, templates)
    if low is not None:
        request.low = low
    if high is not None:
        request.high = high
    if baseline:
        request.baseline = baseline
        request.alpha = alpha
    return request


def parse_similarity(response: pb.SimilarityResponse) -> Similarities:
    """Similarities from a SimilarityResponse."""
    return Similarities(
        similarities=_floats(response.similarities), rewards=_floats(response.rewards)
    )


def trajectory_request(
    trajectories: Sequence[Trajectory], head: str = "", num_frames: int = 0
) -> pb.ScoreTrajectoryRequest:
    """A ScoreTrajectoryRequest; num_frames 0 lets the server use the head's own number."""
    if num_frames < 0:
        raise InvalidArgument(f"num_frames must be 0 (the head's own) or more, got {num_frames}")
    request = pb.ScoreTrajectoryRequest(head=head)
    # 0 is left unset: the head's own number (num_frames is `optional`: an explicit 0 asks for
    # every frame).
    if num_frames:
        request.num_frames = int(num_frames)
    for t, (frames, instruction) in enumerate(trajectories):
        images = to_images(frames, field=f"trajectories[{t}].frames")
        request.trajectories.append(pb.Trajectory(frames=images, instruction=instruction))
    return request


def parse_trajectory(response: pb.ScoreTrajectoryResponse) -> TrajectoryScores:
    """TrajectoryScores from a ScoreTrajectoryResponse."""
    return TrajectoryScores(
        rewards=_floats(response.rewards), normalized=_floats(response.normalized)
    )


def find_head(info: pb.InfoResponse, head: str = "") -> pb.HeadInfo:
    """The HeadInfo `head` names in `info` (an empty name: the only head), as the server picks it.

    Raises NotFound for a name the server does not serve (or when it serves no heads) and
    InvalidArgument for an empty name when it serves several.
    """
    heads = list(info.heads)
    names = ", ".join(h.name for h in heads)
    if not heads:
        what = f"no head named {head!r}: " if head else ""
        raise NotFound(
            f"{what}the server reports no reward heads (start it with --head NAME=PATH; "
            "a server older than ScoreTrajectory reports none either)"
        )
    if not head:
        if len(heads) > 1:
            raise InvalidArgument(
                f"head is empty but the server has several heads; name one of: {names}"
            )
        return heads[0]
    for h in heads:
        if h.name == head:
            return h
    raise NotFound(f"no head named {head!r}; loaded heads: {names}")
