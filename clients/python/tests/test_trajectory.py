"""Trajectory rewards: the frame sampling the head expects, bounded buffering, and ScoreTrajectory
and TrajectoryReward against the real server on snake-clip with its shipped reward head."""

from __future__ import annotations

import asyncio
import warnings
from collections.abc import Iterator
from concurrent import futures
from typing import Any

import grpc
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from helpers import HEAD_NAME, HEAD_PATH, frames, render, snake_frames
from reward_client import (
    NO_RETRY,
    HeadInfo,
    InvalidArgument,
    NotFound,
    NotSupportedByServer,
    RewardClient,
    RewardError,
    ServerInfo,
    Trajectory,
    TrajectoryScores,
    Unimplemented,
)
from reward_client._trajectory import FrameBuffer, uniform_indices
from reward_client.aio import AsyncRewardClient
from reward_client.gym import TrajectoryReward
from reward_client.testing import LocalServer, free_port

TOL = 1e-5
RED, BLUE = (220, 30, 30), (30, 30, 220)


@pytest.mark.parametrize(
    ("length", "n", "expected"),
    [
        (10, 4, [0, 3, 6, 9]),
        (9, 5, [0, 2, 4, 6, 8]),
        (3, 8, [0, 0, 1, 1, 1, 1, 2, 2]),
        (1, 4, [0, 0, 0, 0]),
        (6, 4, [0, 2, 3, 5]),  # 5/3 = 1.67 -> 2, 10/3 = 3.33 -> 3
        (4, 3, [0, 2, 3]),  # 1.5 rounds half up, not to even
        (7, 1, [6]),
    ],
)
def test_uniform_indices(length: int, n: int, expected: list[int]) -> None:
    assert uniform_indices(length, n) == expected


def test_uniform_indices_rejects_empty() -> None:
    with pytest.raises(ValueError):
        uniform_indices(0, 8)


def test_short_episodes_are_sampled_exactly() -> None:
    buffer = FrameBuffer(capacity=64)
    for step in range(40):
        buffer.push(np.full((2, 2, 3), step, dtype=np.uint8))
    steps, chosen = buffer.select(8)
    assert steps == uniform_indices(40, 8)
    assert [int(f[0, 0, 0]) for f in chosen] == steps


def test_long_episodes_stay_bounded_and_keep_first_and_last() -> None:
    buffer = FrameBuffer(capacity=16)
    for step in range(1000):
        buffer.push(np.full((1, 1, 3), step % 256, dtype=np.uint8))
        assert len(buffer.steps) <= 17
    steps, _ = buffer.select(8)
    assert steps[0] == 0 and steps[-1] == 999
    # The stride doubled to 64 (the first power of two with 1000 / stride <= 16), so every ideal
    # index has a held frame within half a stride.
    held = buffer.steps
    assert max(np.diff(held)) <= 64
    ideal = uniform_indices(1000, 8)
    assert all(abs(s - i) <= 32 for s, i in zip(steps, ideal, strict=True)), (steps, ideal)
    buffer.clear()
    assert buffer.length == 0 and buffer.steps == []


def test_held_frames_are_every_frame_of_short_episodes() -> None:
    """What TrajectoryReward sends for a head that pools every frame (num_frames 0)."""
    buffer = FrameBuffer(capacity=4)
    for step in range(4):
        buffer.push(np.full((1, 1, 3), step, dtype=np.uint8))
    steps, held = buffer.held()
    assert steps == [0, 1, 2, 3] and [int(f[0, 0, 0]) for f in held] == steps
    for step in range(4, 11):
        buffer.push(np.full((1, 1, 3), step, dtype=np.uint8))
    steps, _ = buffer.held()
    assert steps[0] == 0 and steps[-1] == 10 and len(steps) <= 5


def test_info_describes_the_served_head(head_client: RewardClient) -> None:
    info = head_client.info()
    assert [h.name for h in info.heads] == [HEAD_NAME]
    head = info.heads[0]
    assert isinstance(info, ServerInfo) and isinstance(head, HeadInfo)
    assert head.path == HEAD_PATH
    assert head.num_frames == 8 and head.pooling == "mean" and head.hidden > 0
    assert head.reward_std > 0 and np.isfinite(head.reward_mean)
    assert len(head.sha256) == 64
    assert head.clip_fingerprint == info.model_fingerprint


def test_a_server_without_heads_reports_none(client: RewardClient) -> None:
    assert client.info().heads == ()


def test_rewards_are_one_per_trajectory_on_the_heads_scale(head_client: RewardClient) -> None:
    head = head_client.info().heads[0]
    trajectories = [
        (frames(30, seed=1), "turn the snake red"),
        (frames(3, seed=2), "curl into a circle"),
        (frames(1, seed=3)[0], "make the snake a line"),  # one (H, W, 3) frame
    ]
    scores = head_client.score_trajectory(trajectories, head=HEAD_NAME)
    assert isinstance(scores, TrajectoryScores)
    for values in (scores.rewards, scores.normalized):
        assert values.shape == (3,) and values.dtype == np.float32
        assert np.isfinite(values).all()
    np.testing.assert_allclose(
        scores.rewards, scores.normalized * head.reward_std + head.reward_mean, atol=TOL
    )


def test_scores_are_deterministic_and_independent_of_the_batch(head_client: RewardClient) -> None:
    trajectories = [
        (frames(12, seed=4), "turn the snake red"),
        (frames(5, seed=5), "turn the snake blue"),
    ]
    first = head_client.score_trajectory(trajectories)
    again = head_client.score_trajectory(trajectories)
    np.testing.assert_allclose(again.rewards, first.rewards, atol=TOL)
    np.testing.assert_allclose(again.normalized, first.normalized, atol=TOL)
    alone = [head_client.score_trajectory([t]).rewards[0] for t in trajectories]
    np.testing.assert_allclose(alone, first.rewards, atol=TOL)
    # An empty head picks the only one; num_frames None (the default) is the head's own 8.
    named = head_client.score_trajectory(trajectories, head=HEAD_NAME, num_frames=8)
    np.testing.assert_allclose(named.rewards, first.rewards, atol=TOL)


def test_the_head_follows_the_instruction(head_client: RewardClient) -> None:
    red, blue = snake_frames(RED), snake_frames(BLUE)
    scores = head_client.score_trajectory(
        [
            (red, "turn the snake red"),
            (red, "turn the snake blue"),
            (blue, "turn the snake blue"),
            (blue, "turn the snake red"),
        ]
    ).rewards
    assert scores[0] > scores[1] + 0.5, scores
    assert scores[2] > scores[3] + 0.5, scores


def test_the_clients_sampling_is_the_servers(head_client: RewardClient) -> None:
    """The frames uniform_indices picks, sent alone, score as the whole trajectory does."""
    episode = frames(30, seed=6)
    whole = head_client.score_trajectory([(episode, "turn the snake red")]).rewards
    picked = episode[uniform_indices(30, 8)]
    sampled = head_client.score_trajectory([(picked, "turn the snake red")], num_frames=8).rewards
    np.testing.assert_allclose(sampled, whole, atol=TOL)
    # Another N is honoured: first and last frame only.
    ends = head_client.score_trajectory([(episode, "turn the snake red")], num_frames=2).rewards
    alone = head_client.score_trajectory([(episode[[0, 29]], "turn the snake red")], num_frames=2)
    np.testing.assert_allclose(ends, alone.rewards, atol=TOL)
    assert not np.allclose(ends, whole, atol=TOL)


def test_num_frames_0_is_every_frame_and_none_the_heads_own(head_client: RewardClient) -> None:
    length, instruction = 13, "turn the snake red"
    episode = [(frames(length, seed=9), instruction)]
    every = head_client.score_trajectory(episode, num_frames=0)
    all_of_them = head_client.score_trajectory(episode, num_frames=length)
    np.testing.assert_allclose(every.rewards, all_of_them.rewards, atol=TOL)
    np.testing.assert_allclose(every.normalized, all_of_them.normalized, atol=TOL)
    default = head_client.score_trajectory(episode)
    own = head_client.score_trajectory(episode, num_frames=8)
    np.testing.assert_allclose(default.rewards, own.rewards, atol=TOL)
    # 8 of the 13 frames are not all 13: an unset num_frames is not 0.
    assert abs(float(every.rewards[0]) - float(default.rewards[0])) > 1e-3, (every, default)


@pytest.mark.parametrize(
    "num_frames", [-1, True, 2.5, "8", 2**32], ids=["negative", "bool", "float", "str", "uint32"]
)
def test_bad_num_frames_are_refused_before_sending(num_frames: Any) -> None:
    # Nothing listens on the port: an error other than InvalidArgument would mean it was sent.
    with RewardClient(f"127.0.0.1:{free_port()}", timeout=5, retry=NO_RETRY) as c:
        with pytest.raises(InvalidArgument, match=r"num_frames must be None \(the head's own N\)"):
            c.score_trajectory([(frames(2), "x")], num_frames=num_frames)


def test_an_unknown_head_is_not_found(head_client: RewardClient) -> None:
    with pytest.raises(NotFound) as caught:
        head_client.score_trajectory([(frames(2), "turn the snake red")], head="nope")
    error = caught.value
    assert error.code == grpc.StatusCode.NOT_FOUND and error.rpc == "ScoreTrajectory"
    assert "nope" in error.message and HEAD_NAME in error.message  # it lists the loaded heads
    assert isinstance(error, RewardError) and isinstance(error, LookupError)


def test_a_server_without_heads_says_how_to_load_one(client: RewardClient) -> None:
    with pytest.raises(NotFound, match="--head NAME=PATH"):
        client.score_trajectory([(frames(2), "turn the snake red")])


@pytest.mark.parametrize(
    ("trajectories", "message"),
    [
        ([(frames(2), "x"), ([], "x")], "trajectories[1].frames is empty"),
        ([(frames(2), "x"), (frames(2), "x"), (frames(2), "")], "trajectories[2].instruction"),
        ([(frames(1), "x"), ([frames(1)[0], b"not an image"], "x")], "trajectories[1].frames[1]"),
        ([], "trajectories is empty"),
    ],
    ids=["empty-frames", "empty-instruction", "undecodable-frame", "no-trajectories"],
)
def test_server_rejections_name_the_trajectory(
    head_client: RewardClient, trajectories: list[Trajectory], message: str
) -> None:
    with pytest.raises(InvalidArgument) as caught:
        head_client.score_trajectory(trajectories)
    assert caught.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert caught.value.rpc == "ScoreTrajectory"
    assert message in caught.value.message


def test_bad_frames_and_num_frames_are_refused_before_sending(head_client: RewardClient) -> None:
    bad = np.zeros((4, 4, 3), dtype=np.float32)
    with pytest.raises(InvalidArgument, match=r"trajectories\[1\]\.frames\[2\]: .*float32"):
        head_client.score_trajectory([(frames(2), "x"), ([*frames(2), bad], "x")])
    with pytest.raises(InvalidArgument, match="num_frames"):
        head_client.score_trajectory([(frames(2), "x")], num_frames=-1)


def test_too_many_sampled_frames_is_the_servers_invalid_argument(head_client: RewardClient) -> None:
    limit = head_client.info().max_images_per_request
    trajectories = [(frames(8, 8, 8, seed=t), "x") for t in range(limit // 8 + 1)]
    with pytest.raises(InvalidArgument, match=f"more than the limit of {limit}"):
        head_client.score_trajectory(trajectories)


def test_async_score_trajectory_matches_the_blocking_client(
    head_server: LocalServer, head_client: RewardClient
) -> None:
    trajectories = [(frames(6, seed=7), "turn the snake red"), (frames(2, seed=8), "curl up")]

    async def calls() -> tuple[TrajectoryScores, tuple[HeadInfo, ...]]:
        async with AsyncRewardClient(head_server.address, timeout=60) as c:
            scores = await c.score_trajectory(trajectories)
            with pytest.raises(NotFound):
                await c.score_trajectory(trajectories, head="nope")
            with pytest.raises(InvalidArgument, match=r"trajectories\[1\]\.frames is empty"):
                await c.score_trajectory([trajectories[0], ([], "x")])
            return scores, (await c.info()).heads

    scores, heads = asyncio.run(calls())
    assert heads == head_client.info().heads
    expected = head_client.score_trajectory(trajectories)
    np.testing.assert_allclose(scores.rewards, expected.rewards, atol=TOL)
    np.testing.assert_allclose(scores.normalized, expected.normalized, atol=TOL)


@pytest.fixture()
def server_without_the_rpc() -> Iterator[str]:
    """A gRPC server that serves no method at all, so it answers ScoreTrajectory with UNIMPLEMENTED
    exactly as a reward-server from before the RPC does (gRPC's own answer to an unknown method)."""
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=1))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield f"127.0.0.1:{port}"
    server.stop(None)


def test_a_server_without_the_rpc_raises_not_supported(server_without_the_rpc: str) -> None:
    with RewardClient(server_without_the_rpc, timeout=10) as c:
        assert c.supports("ScoreTrajectory")  # the stubs have it; the server does not
        with pytest.raises(NotSupportedByServer) as caught:
            c.score_trajectory([(frames(2), "x")])
    assert caught.value.code == grpc.StatusCode.UNIMPLEMENTED
    assert caught.value.rpc == "ScoreTrajectory" and isinstance(caught.value, Unimplemented)

    async def call() -> None:
        async with AsyncRewardClient(server_without_the_rpc, timeout=10) as c:
            await c.score_trajectory([(frames(2), "x")])

    with pytest.raises(NotSupportedByServer):
        asyncio.run(call())


def cartpole(max_steps: int) -> gym.Env:
    """CartPole-v1 rendering 600x400 rgb_array frames, truncated after max_steps."""
    return gym.make("CartPole-v1", render_mode="rgb_array", max_episode_steps=max_steps)


def test_trajectory_reward_scores_each_episode_at_its_end(head_client: RewardClient) -> None:
    instruction, env_weight, weight = "balance the pole", 0.5, 2.0
    env = TrajectoryReward(
        cartpole(12), head_client, instruction, env_weight=env_weight, trajectory_weight=weight
    )
    assert env.head == HEAD_NAME and env.num_frames == 8  # the head's own, from Info
    env.action_space.seed(0)
    for episode in range(2):
        env.reset(seed=episode)
        rendered = [render(env)]  # what the wrapper buffered: the reset frame, then each step's
        done = False
        while not done:
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            rendered.append(render(env))
            done = terminated or truncated
            if not done:
                assert reward == pytest.approx(env_weight * 1.0)
                assert "trajectory_reward" not in info
        assert info["trajectory_steps"] == uniform_indices(len(rendered), 8)
        # The server sampling the whole episode gives the reward the wrapper got.
        direct = head_client.score_trajectory([(np.stack(rendered), instruction)])
        assert info["trajectory_reward"] == pytest.approx(float(direct.rewards[0]), abs=TOL)
        assert info["trajectory_reward_normalized"] == pytest.approx(
            float(direct.normalized[0]), abs=TOL
        )
        assert reward == pytest.approx(env_weight * 1.0 + weight * info["trajectory_reward"])
    env.close()


def test_trajectory_reward_normalized_and_own_num_frames(head_client: RewardClient) -> None:
    env = TrajectoryReward(
        cartpole(5), head_client, "balance the pole", num_frames=2, normalized=True
    )
    assert env.num_frames == 2
    env.reset(seed=3)
    done = False
    while not done:
        _, reward, terminated, truncated, info = env.step(0)
        done = terminated or truncated
    assert info["trajectory_steps"] == [0, 5]
    assert reward == pytest.approx(info["trajectory_reward_normalized"])
    env.close()


def test_trajectory_reward_num_frames_0_sends_every_frame(head_client: RewardClient) -> None:
    instruction = "balance the pole"
    env = TrajectoryReward(cartpole(6), head_client, instruction, num_frames=0)
    assert env.num_frames == 0
    env.reset(seed=4)
    rendered = [render(env)]
    done = False
    while not done:
        _, reward, terminated, truncated, info = env.step(0)
        rendered.append(render(env))
        done = terminated or truncated
    assert info["trajectory_steps"] == list(range(len(rendered)))
    episode = [(np.stack(rendered), instruction)]
    every = head_client.score_trajectory(episode, num_frames=0)
    assert info["trajectory_reward"] == pytest.approx(float(every.rewards[0]), abs=TOL)
    assert reward == pytest.approx(info["trajectory_reward"])
    # The head's own 8 frames of this 7-frame episode (repeats) score otherwise.
    own = head_client.score_trajectory(episode)
    assert abs(info["trajectory_reward"] - float(own.rewards[0])) > 1e-4
    env.close()


def test_trajectory_reward_checks_the_head_at_construction(
    head_client: RewardClient, client: RewardClient
) -> None:
    with pytest.raises(NotFound, match="loaded heads: synth"):
        TrajectoryReward(cartpole(5), head_client, "x", head="nope")
    with pytest.raises(NotFound, match="--head NAME=PATH"):
        TrajectoryReward(cartpole(5), client, "x")  # tiny-clip, served without heads
    with pytest.raises(ValueError, match="rgb_array"):
        TrajectoryReward(gym.make("CartPole-v1"), head_client, "x")
    with pytest.raises(ValueError, match="num_frames"):
        TrajectoryReward(cartpole(5), head_client, "x", num_frames=-1)
    with pytest.raises(ValueError, match="num_frames"):
        TrajectoryReward(cartpole(5), head_client, "x", num_frames=2.0)  # type: ignore[arg-type]


def test_trajectory_reward_passes_check_env(head_client: RewardClient) -> None:
    env = TrajectoryReward(cartpole(50), head_client, "balance the pole", head=HEAD_NAME)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    expected = ("different from the unwrapped version", "Box observation space")
    assert [str(w.message) for w in caught if not any(e in str(w.message) for e in expected)] == []
    assert env.spec is not None
    rebuilt = env.spec.make()
    assert isinstance(rebuilt, TrajectoryReward) and rebuilt.client is head_client
    assert (rebuilt.instruction, rebuilt.head) == ("balance the pole", HEAD_NAME)
    rebuilt.close()
    env.close()
