"""Trajectory rewards: the frame sampling the head expects, bounded buffering, and today's typed
refusal (the server's proto has no ScoreTrajectory RPC yet)."""

from __future__ import annotations

import grpc
import gymnasium as gym
import numpy as np
import pytest
from helpers import frames
from reward_client import NotSupportedByServer, RewardClient
from reward_client.gym import TrajectoryReward
from reward_client.trajectory import FrameBuffer, uniform_indices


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


def test_score_trajectory_raises_not_supported(client: RewardClient) -> None:
    with pytest.raises(NotSupportedByServer) as caught:
        client.score_trajectory(
            [(frames(8), "balance the pole"), (frames(3), "push the cart")], num_frames=8
        )
    assert caught.value.code == grpc.StatusCode.UNIMPLEMENTED
    assert caught.value.rpc == "ScoreTrajectory"


def test_trajectory_wrapper_refuses_at_construction(client: RewardClient) -> None:
    env = gym.make("CartPole-v1", render_mode="rgb_array")
    with pytest.raises(NotSupportedByServer, match="ScoreTrajectory"):
        TrajectoryReward(env, client, "balance the pole")
