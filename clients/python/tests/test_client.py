"""Every RPC of the blocking client against the real server, checked against the server's math."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import grpc
import numpy as np
import pytest

from helpers import frames, normalize, png, start_server, vlm_rm_reward
from reward_client import (
    NO_RETRY,
    DeadlineExceeded,
    Embeddings,
    HeadInfo,
    InvalidArgument,
    NotFound,
    PromptInfo,
    RewardClient,
    RewardError,
    ServerInfo,
    Similarities,
    Templates,
    TowerInfo,
)
from reward_client._proto import reward_pb2 as pb
from reward_client.testing import LocalServer, free_port

TOL = 1e-5


def test_info_describes_the_served_model(client: RewardClient) -> None:
    info = client.info()
    assert isinstance(info, ServerInfo)
    assert info.embedding_dim == 32
    assert info.image_size == 224
    assert info.context_length == 77
    assert info.model_path.endswith("tiny-clip")
    assert len(info.model_fingerprint) == 64
    assert info.max_images_per_request >= 1
    assert info.device == "cpu" and info.server_version
    assert info.precision == "fp32" and not info.quantized
    # The tests run the reference path (REWARD_DEVICE=cpu in the Makefile): exact by definition.
    assert info.device_reason == "--device cpu" and info.fidelity == 1.0
    for tower, onnx in ((info.vision, "vision_model"), (info.text, "text_model")):
        assert isinstance(tower, TowerInfo)
        assert tower.max_batch >= 1 and tower.queue_size >= 1 and onnx in tower.onnx_file
    assert info.heads == () and info.prompts == ()
    with pytest.raises(dataclasses.FrozenInstanceError):
        info.embedding_dim = 64  # type: ignore[misc]
    assert client.info() == info


INFO_TYPES = [
    (ServerInfo, pb.InfoResponse),
    (TowerInfo, pb.TowerInfo),
    (HeadInfo, pb.HeadInfo),
    (PromptInfo, pb.PromptInfo),
]


@pytest.mark.parametrize(("typed", "message"), INFO_TYPES, ids=lambda t: t.__name__)
def test_info_dataclasses_have_every_field_of_the_proto(typed: type, message: Any) -> None:
    names = [f.name for f in dataclasses.fields(typed)]
    proto = list(message.DESCRIPTOR.fields_by_name)
    missing = [name for name in proto if name not in names]
    assert not missing, f"{typed.__name__} lacks the proto's {missing}: add them"
    # Only random_weights may be newer than the stubs in use.
    assert set(names) - set(proto) <= {"random_weights"}


def _filled(message_type: Any, seed: int) -> Any:
    """A message of `message_type` whose scalar fields all hold values other than the defaults."""
    values: dict[str, Any] = {}
    for i, f in enumerate(message_type.DESCRIPTOR.fields):
        if f.message_type is not None:
            continue
        if f.type == f.TYPE_STRING:
            values[f.name] = f"{f.name}-{seed}"
        elif f.type == f.TYPE_BOOL:
            values[f.name] = True
        elif f.type in (f.TYPE_FLOAT, f.TYPE_DOUBLE):
            values[f.name] = 0.5 + i + seed
        else:
            values[f.name] = 7 + i + seed
    return message_type(**values)


def test_server_info_reads_every_field_of_an_info_response() -> None:
    response = _filled(pb.InfoResponse, 0)
    response.vision.CopyFrom(_filled(pb.TowerInfo, 1))
    response.text.CopyFrom(_filled(pb.TowerInfo, 2))
    response.heads.extend([_filled(pb.HeadInfo, 3), _filled(pb.HeadInfo, 4)])
    response.prompts.append(_filled(pb.PromptInfo, 5))
    info = ServerInfo.from_proto(response)

    def same(typed: Any, message: Any) -> None:
        for f in message.DESCRIPTOR.fields:
            value = getattr(typed, f.name)
            if f.is_repeated:
                assert isinstance(value, tuple) and len(value) == len(getattr(message, f.name))
                for item, item_message in zip(value, getattr(message, f.name), strict=True):
                    same(item, item_message)
            elif f.message_type is not None:
                same(value, getattr(message, f.name))
            else:
                assert value == getattr(message, f.name), f.name

    same(info, response)
    assert isinstance(info.heads[1], HeadInfo) and info.heads[1].name == "name-4"
    assert isinstance(info.prompts[0], PromptInfo) and isinstance(info.text, TowerInfo)
    # An empty response (an older server sends fewer fields) reads as the defaults.
    assert ServerInfo.from_proto(pb.InfoResponse()) == ServerInfo()


def test_embed_returns_unit_float32_arrays_in_request_order(client: RewardClient) -> None:
    batch = frames(3)
    result = client.embed(batch, ["a pole", "a cart", "a pole"])
    assert isinstance(result, Embeddings)
    assert result.images.shape == (3, 32) and result.images.dtype == np.float32
    assert result.texts.shape == (3, 32) and result.texts.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(result.images, axis=1), 1, atol=TOL)
    np.testing.assert_allclose(np.linalg.norm(result.texts, axis=1), 1, atol=TOL)
    np.testing.assert_allclose(result.texts[0], result.texts[2], atol=TOL)
    assert not np.allclose(result.texts[0], result.texts[1])
    # Each frame alone gives its row of the batch, in order.
    for i in range(3):
        alone = client.embed(batch[i]).images
        assert alone.shape == (1, 32)
        np.testing.assert_allclose(alone[0], result.images[i], atol=TOL)


def test_embed_texts_only_and_images_only(client: RewardClient) -> None:
    texts_only = client.embed(texts="a red snake")
    assert texts_only.texts.shape == (1, 32) and texts_only.images.shape[0] == 0
    images_only = client.embed(frames(2))
    assert images_only.images.shape == (2, 32) and images_only.texts.shape[0] == 0


def test_raw_frames_png_bytes_and_mixed_sizes_agree(client: RewardClient) -> None:
    small, large = frames(1, 40, 56, seed=1)[0], frames(1, 120, 90, seed=2)[0]
    raw = client.embed([small, large]).images
    encoded = client.embed([png(small), png(large)]).images
    np.testing.assert_allclose(raw, encoded, atol=TOL)


def test_non_contiguous_frames_are_sent_as_their_pixels(client: RewardClient) -> None:
    batch = frames(2, seed=3)
    flipped = batch[:, :, ::-1]
    assert not flipped.flags.c_contiguous
    np.testing.assert_allclose(
        client.embed(flipped).images, client.embed(np.ascontiguousarray(flipped)).images, atol=TOL
    )


def test_similarity_is_the_cosine_and_the_snake_reward(client: RewardClient) -> None:
    batch = frames(4, seed=4)
    text = "a cart pole balancing"
    result = client.similarity(batch, text)
    assert isinstance(result, Similarities)
    assert result.similarities.shape == (4,) and result.similarities.dtype == np.float32
    embedded = client.embed(batch, [text])
    expected = embedded.images @ embedded.texts[0]
    np.testing.assert_allclose(result.similarities, expected, atol=TOL)
    np.testing.assert_allclose(result.rewards, (expected - 0.2) / 0.2 - 1, atol=1e-4)
    custom = client.similarity(batch, text, low=0.0, high=0.5)
    np.testing.assert_allclose(custom.rewards, expected / 0.5 - 1, atol=1e-4)


def test_templates_photo_and_custom_are_applied(client: RewardClient) -> None:
    frame = frames(1, seed=5)
    photo = client.similarity(frame, "cart", templates="photo")
    wrapped = client.embed(frame, ["a photo of a cart."])
    np.testing.assert_allclose(photo.similarities, wrapped.images @ wrapped.texts[0], atol=TOL)
    custom = client.similarity(frame, "cart", templates=["a {} on a track", "the {} moves"])
    prompts = client.embed(frame, ["a cart on a track", "the cart moves"])
    ensembled = normalize(prompts.texts.mean(axis=0))
    np.testing.assert_allclose(custom.similarities, prompts.images @ ensembled, atol=TOL)
    imagenet = client.similarity(frame, "cart", templates="imagenet80")
    assert np.isfinite(imagenet.similarities).all()
    assert not np.allclose(imagenet.similarities, photo.similarities)


def test_baseline_gives_the_vlm_rm_reward(client: RewardClient) -> None:
    batch = frames(3, seed=6)
    result = client.similarity(batch, "pole upright", baseline="pole", alpha=0.5)
    e = client.embed(batch, ["pole upright", "pole"])
    expected = vlm_rm_reward(e.images, e.texts[0], e.texts[1], 0.5)
    np.testing.assert_allclose(result.rewards, expected, atol=1e-4)
    np.testing.assert_allclose(result.similarities, e.images @ e.texts[0], atol=TOL)


GOALS = ("a red snake", "a cart on a track", "a pole standing upright")
"""Three goals of a multi-task batch."""


@pytest.mark.parametrize(
    "templates",
    [None, "photo", "imagenet80", ["a {} on a track", "the {} moves"]],
    ids=["verbatim", "photo", "imagenet80", "custom"],
)
def test_per_frame_texts_equal_one_call_per_goal(
    client: RewardClient, templates: Templates
) -> None:
    batch = frames(6, seed=8)
    texts = [GOALS[g] for g in (0, 1, 2, 0, 2, 1)]  # each goal twice, out of order
    got = client.similarity(batch, texts=texts, templates=templates, low=0.1, high=0.3)
    assert got.similarities.shape == (6,) and got.rewards.shape == (6,)
    for goal in GOALS:
        rows = [i for i, t in enumerate(texts) if t == goal]
        alone = client.similarity(batch[rows], goal, templates=templates, low=0.1, high=0.3)
        np.testing.assert_allclose(got.similarities[rows], alone.similarities, atol=TOL)
        np.testing.assert_allclose(got.rewards[rows], alone.rewards, atol=1e-4)
    # A list in the text position is the same per-frame goals.
    positional = client.similarity(batch, texts, templates=templates, low=0.1, high=0.3)
    np.testing.assert_allclose(positional.similarities, got.similarities, atol=TOL)
    # The goals matter: one shared goal scores the same frames differently.
    shared = client.similarity(batch, GOALS[0], templates=templates, low=0.1, high=0.3)
    assert not np.allclose(got.similarities, shared.similarities, atol=1e-4)


def test_per_frame_texts_with_a_baseline_give_each_goals_vlm_rm_reward(
    client: RewardClient,
) -> None:
    batch = frames(4, seed=9)
    texts = ["pole upright", "cart moving", "cart moving", "pole upright"]
    got = client.similarity(batch, texts=texts, baseline="pole", alpha=0.5)
    e = client.embed(batch, ["pole upright", "cart moving", "pole"])
    goal = e.texts[[0, 1, 1, 0]]
    expected = [vlm_rm_reward(e.images[i], goal[i], e.texts[2], 0.5) for i in range(4)]
    np.testing.assert_allclose(got.rewards, expected, atol=1e-4)
    np.testing.assert_allclose(got.similarities, np.sum(e.images * goal, axis=1), atol=TOL)
    for goal_text in ("pole upright", "cart moving"):
        rows = [i for i, t in enumerate(texts) if t == goal_text]
        alone = client.similarity(batch[rows], goal_text, baseline="pole", alpha=0.5)
        np.testing.assert_allclose(got.rewards[rows], alone.rewards, atol=1e-4)


@pytest.mark.parametrize(
    ("goals", "message"),
    [
        ({"text": "a pole", "texts": ["a pole", "a cart"]}, "text and texts are both given"),
        ({}, "similarity needs a goal: pass text"),
        ({"texts": ["a pole"]}, "texts has 1 items but frames has 2 images"),
        ({"texts": ["a pole", "a cart", "a pole"]}, "texts has 3 items but frames has 2 images"),
        ({"texts": "ab"}, "texts must be a sequence of strings, one per frame, got a str"),
        ({"texts": ["a pole", 3]}, r"texts\[1\] must be a str, got int"),
        # A list in the text position is per-frame goals, checked as texts.
        ({"text": ["a pole", "a cart", "a pole"]}, "texts has 3 items but frames has 2 images"),
        ({"text": ["a pole"], "texts": ["a cart"]}, "text and texts are both given"),
    ],
    ids=[
        "both",
        "neither",
        "too-few",
        "too-many",
        "str",
        "not-a-str",
        "text-list",
        "list-and-texts",
    ],
)
def test_goal_arguments_are_checked_before_sending(goals: dict[str, Any], message: str) -> None:
    # Nothing listens on the port: an error other than InvalidArgument would mean it was sent.
    with RewardClient(f"127.0.0.1:{free_port()}", timeout=5, retry=NO_RETRY) as c:
        with pytest.raises(InvalidArgument, match=message) as caught:
            c.similarity(frames(2), **goals)
    assert caught.value.code == grpc.StatusCode.INVALID_ARGUMENT


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda c: c.similarity(frames(1), ""), "text is empty"),
        (lambda c: c.similarity(frames(2), texts=["a pole", " "]), "texts[1] is empty"),
        (lambda c: c.embed(), "request is empty"),
        (lambda c: c.similarity(frames(1), "x", templates=["no placeholder"]), "{}"),
        (lambda c: c.embed([b"not an image"]), "images[0]"),
    ],
    ids=[
        "empty-text",
        "empty-goal-in-texts",
        "empty-embed",
        "template-without-placeholder",
        "undecodable-bytes",
    ],
)
def test_server_rejections_raise_invalid_argument(
    client: RewardClient, call: Callable[[RewardClient], object], message: str
) -> None:
    with pytest.raises(InvalidArgument) as caught:
        call(client)
    error = caught.value
    assert error.code == grpc.StatusCode.INVALID_ARGUMENT
    assert message in error.message
    assert isinstance(error, RewardError) and isinstance(error, ValueError)
    assert "INVALID_ARGUMENT" in str(error)


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (np.zeros((4, 4, 3), dtype=np.float32), "float32"),
        (np.zeros((4, 4, 4), dtype=np.uint8), "(4, 4, 4)"),
        (np.zeros((4, 4), dtype=np.uint8), "(4, 4)"),
        (np.zeros((0, 4, 3), dtype=np.uint8), "empty"),
    ],
    ids=["float", "rgba", "grey", "zero-height"],
)
def test_bad_frames_raise_invalid_argument_before_sending(
    client: RewardClient, bad: np.ndarray, message: str
) -> None:
    with pytest.raises(InvalidArgument) as caught:
        client.similarity([frames(1)[0], bad], "x")
    assert caught.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert message in caught.value.message


def test_unknown_template_set_is_invalid_argument(client: RewardClient) -> None:
    with pytest.raises(InvalidArgument, match="unknown template set"):
        client.similarity(frames(1), "x", templates="imagenet81")


def test_too_many_images_is_the_servers_invalid_argument() -> None:
    server = start_server("--max-images-per-request", "2")
    try:
        with RewardClient(server.address) as c:
            with pytest.raises(InvalidArgument) as caught:
                c.similarity(frames(3), "x")
            assert caught.value.code == grpc.StatusCode.INVALID_ARGUMENT
            assert "3" in caught.value.message and "2" in caught.value.message
    finally:
        server.stop()


def test_deadline_raises_deadline_exceeded(server: LocalServer) -> None:
    with RewardClient(server.address, timeout=0.001) as c:
        with pytest.raises(DeadlineExceeded) as caught:
            c.similarity(frames(16, 400, 600), "x")
    assert caught.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
    assert isinstance(caught.value, TimeoutError)


def test_score_trajectory_without_heads_is_not_found(client: RewardClient) -> None:
    # The shared server runs tiny-clip without --head; test_trajectory.py scores with a real head.
    assert client.supports("ScoreTrajectory")
    with pytest.raises(NotFound) as caught:
        client.score_trajectory([(frames(4), "balance the pole")], head="default")
    assert caught.value.code == grpc.StatusCode.NOT_FOUND
    assert "ScoreTrajectory" in str(caught.value) and "--head NAME=PATH" in caught.value.message


def test_gzip_compression_gives_the_same_results(server: LocalServer) -> None:
    batch = frames(2, seed=7)
    with RewardClient(server.address) as plain:
        expected = plain.similarity(batch, "x").similarities
    with RewardClient(server.address, compression="gzip") as gzipped:
        got = gzipped.similarity(batch, "x").similarities
    np.testing.assert_allclose(got, expected, atol=TOL)


def test_unknown_compression_is_rejected_at_construction() -> None:
    with pytest.raises(ValueError, match="compression"):
        RewardClient("127.0.0.1:1", compression="brotli")
