"""Requests out and results in, shared by the blocking and the asyncio client.

Both clients differ only in how they wait, so everything about the wire format lives here: the
proto messages are built from Python arguments, and responses become frozen dataclasses of numpy
arrays (Info's a ServerInfo of plain values). Each client method is one `Call` (the RPC, its
request, how to read its response) made by a function below, which the client runs and waits
for in its own way.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from dataclasses import field as dataclass_field
from typing import Any, Generic, TypeVar

import numpy as np

from ._errors import InvalidArgument, NotFound
from ._frames import Frames, to_images
from ._proto import reward_pb2 as pb

TEMPLATE_SETS: dict[str, Any] = {
    "none": pb.TEMPLATE_SET_NONE,
    "photo": pb.TEMPLATE_SET_PHOTO,
    "imagenet80": pb.TEMPLATE_SET_IMAGENET80,
}
"""Named template sets; pass a list of strings containing "{}" for custom templates."""

Templates = str | Sequence[str] | None
"""None (the server's default: the text verbatim), a TEMPLATE_SETS name, or custom templates."""

Trajectory = tuple[Frames, str]
"""One trajectory: its frames in time order and its natural-language instruction (verbatim)."""

GoalVector = np.ndarray | Sequence[float]
"""A goal vector: a 1-D numpy array or sequence of floats, as many as the model's embeddings
have (`info().embedding_dim`); the server normalises it."""


@dataclass(frozen=True)
class Embeddings:
    """L2-normalised embeddings: `images` is (N, D) and `texts` is (M, D), float32, in request
    order."""

    images: np.ndarray
    texts: np.ndarray


@dataclass(frozen=True)
class Similarities:
    """Per-frame cosine `similarities` and `rewards` (scaled, or VLM-RM with a baseline), float32
    (N,)."""

    similarities: np.ndarray
    rewards: np.ndarray


@dataclass(frozen=True)
class TrajectoryScores:
    """Per-trajectory head outputs, float32 (T,) in request order: `rewards` on the training
    data's scale and `normalized`, the head's raw z-scored output
    (rewards = normalized * reward_std + reward_mean, with the head's `HeadInfo`)."""

    rewards: np.ndarray
    normalized: np.ndarray


@dataclass(frozen=True)
class TowerInfo:
    """Limits of one tower's batcher (`ServerInfo.vision`, `ServerInfo.text`)."""

    max_batch: int = 0
    """Most items in one ONNX run."""
    max_delay_us: int = 0
    """Longest a job waits for company, in microseconds."""
    queue_size: int = 0
    """Most jobs waiting in the queue."""
    onnx_file: str = ""
    """The ONNX file the tower runs."""


@dataclass(frozen=True)
class HeadInfo:
    """A trajectory reward head the server serves (the RoboReward recipe), `ServerInfo.heads`."""

    name: str = ""
    """The name `score_trajectory(head=...)` takes."""
    path: str = ""
    """The head file it was loaded from; the server reloads it when the file changes."""
    num_frames: int = 0
    """Frames sampled from each trajectory (0: every frame)."""
    pooling: str = ""
    """How frame embeddings are pooled ("mean")."""
    reward_mean: float = 0.0
    """Mean of the training rewards (rewards = normalized * reward_std + reward_mean)."""
    reward_std: float = 0.0
    """Standard deviation of the training rewards."""
    hidden: int = 0
    """Width of the hidden layer."""
    sha256: str = ""
    """SHA-256 of the head file, hex."""
    clip_fingerprint: str = ""
    """Fingerprint of the CLIP the head was trained on (the server's `model_fingerprint`)."""


@dataclass(frozen=True)
class PromptInfo:
    """A learned prompt the server serves (`--prompt NAME=PATH`), `ServerInfo.prompts`."""

    name: str = ""
    """The name `similarity(frames, prompt=...)` takes."""
    path: str = ""
    """The prompt file it was loaded from."""
    goal: str = ""
    """The goal text the learned context vectors precede."""
    context_vectors: int = 0
    """Number of learned context vectors (M)."""
    references: int = 0
    """Reference images it was tuned on (K)."""
    sha256: str = ""
    """SHA-256 of the prompt file, hex."""


@dataclass(frozen=True)
class ServerInfo:
    """What the server runs, from its Info RPC: `client.info()`.

    The attributes are the proto's `InfoResponse` fields, by the same names, so code written
    against the message (`info().heads[0].name`, `info().embedding_dim`) reads them unchanged;
    `heads` and `prompts` are tuples, and the nested messages are the frozen dataclasses
    TowerInfo, HeadInfo and PromptInfo. A field a server does not send (an older one) reads as
    the proto's default: 0, "", False or empty.
    """

    model_path: str = ""
    """The model directory the server loaded."""
    embedding_dim: int = 0
    """Size of every embedding (what `goal_embedding=` must have)."""
    image_size: int = 0
    """Side of the square image the vision tower takes."""
    context_length: int = 0
    """Longest token sequence of the text tower, start and end tokens included."""
    vision: TowerInfo = dataclass_field(default_factory=TowerInfo)
    """The vision tower's batcher."""
    text: TowerInfo = dataclass_field(default_factory=TowerInfo)
    """The text tower's batcher."""
    server_version: str = ""
    """The server's version."""
    quantized: bool = False
    """Whether the int8 quantised model files are in use."""
    max_images_per_request: int = 0
    """Most images accepted in one request."""
    max_pixels_per_image: int = 0
    """Most pixels accepted in one image (width x height)."""
    model_fingerprint: str = ""
    """Fingerprint of the loaded model files (SHA-256 over the ONNX files, hex)."""
    heads: tuple[HeadInfo, ...] = ()
    """The trajectory reward heads loaded (`--head NAME=PATH`), by name."""
    prompts: tuple[PromptInfo, ...] = ()
    """The learned prompts loaded (`--prompt NAME=PATH`), by name."""
    device: str = ""
    """The execution provider the towers run on: "cpu", "cuda:0", "tensorrt:0", "openvino:GPU"."""
    random_weights: bool = False
    """Whether the model's config.json says its weights are random (a test model such as
    models/tiny-clip: its rewards mean nothing). False from servers (and stubs) without it."""
    precision: str = ""
    """Which twin of the graphs the server runs (`--precision`): "fp32", "fp16" or "int8" (the
    same as `quantized`). "" from servers older than the field."""
    device_reason: str = ""
    """Why the towers run on `device`: `--device auto`'s rule, or the explicit `--device`, and any
    fallback. "" from servers older than the field."""
    fidelity: float = 0.0
    """The lowest cosine between the served path's embeddings of the start-up probes and the fp32
    CPU provider's (1.0 on the CPU provider). 0.0 from servers older than the field."""

    @classmethod
    def from_proto(cls, response: Any) -> ServerInfo:
        """The ServerInfo of an `InfoResponse` message."""
        return cls(
            **_proto_fields(cls, response),
            vision=_from_proto(TowerInfo, response.vision),
            text=_from_proto(TowerInfo, response.text),
            heads=tuple(_from_proto(HeadInfo, h) for h in response.heads),
            prompts=tuple(_from_proto(PromptInfo, p) for p in response.prompts),
        )


_NESTED = frozenset({"vision", "text", "heads", "prompts"})

D = TypeVar("D")


def _proto_fields(cls: type, message: Any) -> dict[str, Any]:
    """The scalar fields of dataclass `cls` read from `message` by name; a field the message's
    type lacks (stubs older than the field) is left at the dataclass's default."""
    known = message.DESCRIPTOR.fields_by_name
    return {
        f.name: getattr(message, f.name)
        for f in fields(cls)
        if f.name not in _NESTED and f.name in known
    }


def _from_proto(cls: Callable[..., D], message: Any) -> D:
    """Dataclass `cls` of scalar fields, read from `message` by name."""
    return cls(**_proto_fields(cls, message))  # type: ignore[arg-type]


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


_GOAL_KINDS = (
    "text (one goal for every frame), texts (one goal per frame), prompt (a learned prompt the "
    "server serves) or goal_embedding (a goal vector)"
)


def _names(names: Sequence[str]) -> str:
    """The names joined as in "a and b" or "a, b and c"."""
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def check_goal_embedding(goal_embedding: Any, field: str = "goal_embedding") -> np.ndarray:
    """`goal_embedding` as a float32 vector, checked: 1-D, not empty, numbers that are finite in
    float32. Raises InvalidArgument naming `field` otherwise. Its size and its norm (not zero)
    are the server's to check, against the model it serves."""
    if isinstance(goal_embedding, (str, bytes, bytearray, memoryview)):
        raise InvalidArgument(
            f"{field} must be a 1-D vector of floats, got {type(goal_embedding).__name__}"
        )
    try:
        array = np.asarray(goal_embedding)
    except (TypeError, ValueError) as e:
        raise InvalidArgument(f"{field} must be a 1-D vector of floats: {e}") from None
    if array.dtype.kind not in "iuf":
        raise InvalidArgument(
            f"{field} must be a 1-D vector of floats, got an array of {array.dtype}"
        )
    if array.ndim != 1:
        hint = (
            " (one goal for every frame; for a goal from pictures, image_goal(images) averages "
            "their embeddings into one)"
            if array.ndim == 2
            else ""
        )
        raise InvalidArgument(
            f"{field} must be a 1-D vector, got an array of shape {tuple(array.shape)}{hint}"
        )
    if array.size == 0:
        raise InvalidArgument(f"{field} is empty: it needs one value per embedding dimension")
    with np.errstate(over="ignore", invalid="ignore"):
        values = array.astype(np.float32)
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        i = int(bad[0])
        what = "" if not np.isfinite(array[i]) else " in float32"
        raise InvalidArgument(
            f"{field}[{i}] is {float(array[i])}, not finite{what}: every value must be finite"
        )
    return values


def check_prompt_name(prompt: Any, field: str = "prompt") -> str:
    """A learned prompt's name, checked: a non-empty string (an empty one is an unset field on
    the wire). Raises InvalidArgument naming `field` otherwise; whether the server serves it is
    the server's answer (NotFound)."""
    if not isinstance(prompt, str):
        raise InvalidArgument(
            f"{field} must be the name of a learned prompt (a str), got {type(prompt).__name__}"
        )
    if not prompt:
        raise InvalidArgument(
            f"{field} is empty: name a learned prompt the server serves (info().prompts)"
        )
    return prompt


def _goals(
    text: str | Sequence[str] | None,
    texts: Sequence[str] | None,
    images: int,
    prompt: str | None = None,
    goal_embedding: GoalVector | None = None,
) -> dict[str, Any]:
    """The goal fields of a SimilarityRequest, checked before anything is sent: exactly one of
    `text` (one goal for every image), `texts` (one per image, in image order), `prompt` (a
    learned prompt's name) and `goal_embedding` (a goal vector). A list or tuple passed as
    `text` (`similarity(frames, ["a", "b"])`) is taken as `texts`."""
    if isinstance(text, (list, tuple)) and texts is None:
        text, texts = None, text
    elif isinstance(text, (list, tuple)):
        raise InvalidArgument(
            f"text and texts are both given: pass exactly one goal: {_GOAL_KINDS}"
        )
    given = [
        name
        for name, value in (
            ("text", text),
            ("texts", texts),
            ("prompt", prompt),
            ("goal_embedding", goal_embedding),
        )
        if value is not None
    ]
    if len(given) > 1:
        both = "both" if len(given) == 2 else "all"
        raise InvalidArgument(
            f"{_names(given)} are {both} given: pass exactly one goal: {_GOAL_KINDS}"
        )
    if not given:
        raise InvalidArgument(f"similarity needs a goal: pass {_GOAL_KINDS}")
    if prompt is not None:
        return {"prompt": check_prompt_name(prompt)}
    if goal_embedding is not None:
        vector = check_goal_embedding(goal_embedding)
        return {"goal_embedding": pb.Embedding(values=vector.tolist())}
    if texts is None:
        if not isinstance(text, str):
            raise InvalidArgument(
                f"text must be a str, got {type(text).__name__} "
                "(pass texts=[...] for one goal per frame)"
            )
        return {"text": text}
    if isinstance(texts, (str, bytes)):
        raise InvalidArgument(
            f"texts must be a sequence of strings, one per frame, got a {type(texts).__name__} "
            "(pass text=... for one goal for every frame)"
        )
    try:
        goals = list(texts)
    except TypeError:
        raise InvalidArgument(
            f"texts must be a sequence of strings, one per frame, got {type(texts).__name__}"
        ) from None
    for i, goal in enumerate(goals):
        if not isinstance(goal, str):
            raise InvalidArgument(f"texts[{i}] must be a str, got {type(goal).__name__}")
    if len(goals) != images:
        raise InvalidArgument(
            f"texts has {len(goals)} items but frames has {images} images: texts needs one "
            "goal per frame, in frame order (or pass text=... for one goal for every frame)"
        )
    return {"texts": goals}


def similarity_request(
    frames: Frames,
    text: str | Sequence[str] | None = None,
    templates: Templates = None,
    baseline: str | None = None,
    alpha: float = 0.0,
    low: float | None = None,
    high: float | None = None,
    texts: Sequence[str] | None = None,
    prompt: str | None = None,
    goal_embedding: GoalVector | None = None,
) -> pb.SimilarityRequest:
    """A SimilarityRequest against exactly one goal: `text` (one for every frame), `texts` (one
    per frame, in frame order), `prompt` (a learned prompt the server serves, by name) or
    `goal_embedding` (a goal vector, normalised by the server). Templates apply to text goals
    and to the baseline only. low/high default to the server's 0.2/0.4 when None. Raises
    InvalidArgument, naming the argument, for several goals or none, `texts` not one string per
    frame, an empty or non-string `prompt`, or a `goal_embedding` that is not a non-empty 1-D
    vector of finite floats."""
    images = to_images(frames)
    goals = _goals(text, texts, len(images), prompt, goal_embedding)
    request = pb.SimilarityRequest(images=images, **goals)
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


_MAX_UINT32 = 2**32 - 1


def check_num_frames(num_frames: int | None) -> int | None:
    """`num_frames` checked: None (the head's own N), 0 (every frame) or n > 0 (n frames).

    Raises InvalidArgument naming num_frames for anything else (a negative number, a bool, a
    float, more than a uint32 holds).
    """
    if num_frames is None:
        return None
    if isinstance(num_frames, bool) or not isinstance(num_frames, (int, np.integer)):
        raise InvalidArgument(
            f"num_frames must be None (the head's own N), 0 (every frame) or a positive int, "
            f"got {num_frames!r}"
        )
    if not 0 <= num_frames <= _MAX_UINT32:
        raise InvalidArgument(
            f"num_frames must be None (the head's own N), 0 (every frame) or a positive int, "
            f"got {num_frames}"
        )
    return int(num_frames)


def trajectory_request(
    trajectories: Sequence[Trajectory], head: str = "", num_frames: int | None = None
) -> pb.ScoreTrajectoryRequest:
    """A ScoreTrajectoryRequest. `num_frames`: None leaves the field unset (the head's own N),
    0 asks for every frame of each trajectory, n > 0 for n frames sampled uniformly."""
    frames = check_num_frames(num_frames)
    request = pb.ScoreTrajectoryRequest(head=head)
    if frames is not None:
        # `optional` in the proto: an explicit 0 goes on the wire and means every frame.
        request.num_frames = frames
    for t, (frames_t, instruction) in enumerate(trajectories):
        images = to_images(frames_t, field=f"trajectories[{t}].frames")
        request.trajectories.append(pb.Trajectory(frames=images, instruction=instruction))
    return request


def parse_trajectory(response: pb.ScoreTrajectoryResponse) -> TrajectoryScores:
    """TrajectoryScores from a ScoreTrajectoryResponse."""
    return TrajectoryScores(
        rewards=_floats(response.rewards), normalized=_floats(response.normalized)
    )


def mean_goal(embeddings: np.ndarray) -> np.ndarray:
    """The normalised mean of L2-normalised embeddings (rows), float32 (D,): the image goal of
    `image_goal`. Raises InvalidArgument when there are none or they cancel out."""
    rows = np.asarray(embeddings, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[0] == 0:
        raise InvalidArgument("image_goal needs at least one image")
    mean = rows.mean(axis=0)
    norm = float(np.linalg.norm(mean))
    if not norm > 1e-6:
        raise InvalidArgument(
            "image_goal: the images' embeddings cancel out (their mean is zero), so they give "
            "no goal direction"
        )
    goal: np.ndarray = (mean / norm).astype(np.float32)
    return goal


def parse_image_goal(response: pb.EmbedResponse) -> np.ndarray:
    """The image goal (see mean_goal) from the EmbedResponse of the reference images."""
    return mean_goal(_matrix(response.images))


def find_prompt(info: ServerInfo, name: str) -> PromptInfo:
    """The PromptInfo of the learned prompt `name` in `info`.

    Raises NotFound, with the loaded names, when the server does not serve it (or serves none:
    it was started without --prompt, or is older than learned prompts).
    """
    prompts = list(info.prompts)
    for p in prompts:
        if p.name == name:
            return p
    if not prompts:
        raise NotFound(
            f"no learned prompt named {name!r}: the server serves none (start it with "
            "--prompt NAME=PATH; a server older than learned prompts reports none either)"
        )
    names = ", ".join(p.name for p in prompts)
    raise NotFound(f"no learned prompt named {name!r}; loaded prompts: {names}")


def find_head(info: ServerInfo, head: str = "") -> HeadInfo:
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


R = TypeVar("R")


@dataclass(frozen=True)
class Call(Generic[R]):
    """One RPC to make: its name, the request message, and `parse` for its response.

    `newer_rpc` marks an RPC that older servers lack: their UNIMPLEMENTED becomes
    NotSupportedByServer.
    """

    rpc: str
    request: Any
    parse: Callable[[Any], R]
    newer_rpc: bool = False


def embed_call(images: Frames | None, texts: Sequence[str] | str | None) -> Call[Embeddings]:
    """The Embed call of `client.embed`."""
    return Call("Embed", embed_request(images, texts), parse_embed)


def similarity_call(
    frames: Frames,
    text: str | Sequence[str] | None = None,
    templates: Templates = None,
    baseline: str | None = None,
    alpha: float = 0.0,
    low: float | None = None,
    high: float | None = None,
    texts: Sequence[str] | None = None,
    prompt: str | None = None,
    goal_embedding: GoalVector | None = None,
) -> Call[Similarities]:
    """The Similarity call of `client.similarity`."""
    request = similarity_request(
        frames, text, templates, baseline, alpha, low, high, texts, prompt, goal_embedding
    )
    return Call("Similarity", request, parse_similarity)


def image_goal_call(images: Frames) -> Call[np.ndarray]:
    """The Embed call of `client.image_goal`: the images' embeddings, averaged and normalised.
    Raises InvalidArgument, before sending, when there are no images."""
    request = embed_request(images, None)
    if not request.images:
        raise InvalidArgument("image_goal needs at least one image")
    return Call("Embed", request, parse_image_goal)


def trajectory_call(
    trajectories: Sequence[Trajectory], head: str = "", num_frames: int | None = None
) -> Call[TrajectoryScores]:
    """The ScoreTrajectory call of `client.score_trajectory`."""
    request = trajectory_request(trajectories, head, num_frames)
    return Call("ScoreTrajectory", request, parse_trajectory, newer_rpc=True)


def info_call() -> Call[ServerInfo]:
    """The Info call of `client.info`: the response as a ServerInfo."""
    return Call("Info", pb.InfoRequest(), ServerInfo.from_proto)
