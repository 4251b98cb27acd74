"""ClipReward on a real gymnasium environment rendering rgb_array frames."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from reward_client import RewardClient
from reward_client.gym import ClipReward
from reward_client.testing import LocalServer

PROMPT = "a pole standing upright on a cart"


def cartpole(**kwargs) -> gym.Env:
    """CartPole-v1 rendering 600x400 rgb_array frames."""
    return gym.make("CartPole-v1", render_mode="rgb_array", **kwargs)


def test_clip_reward_over_a_few_hundred_steps(fresh_server: LocalServer) -> None:
    steps, n_eval, env_weight, clip_weight = 300, 5, 0.5, 2.0
    with RewardClient(fresh_server.address, timeout=60) as client:
        env = ClipReward(
            cartpole(),
            client,
            PROMPT,
            n_eval=n_eval,
            env_weight=env_weight,
            clip_weight=clip_weight,
        )
        env.action_space.seed(0)
        env.reset(seed=0)
        since_reset, evaluated, episodes, checked = 0, 0, 0, 0
        for _ in range(steps):
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            since_reset += 1
            assert info["env_reward"] == 1.0  # CartPole pays 1 a step
            if since_reset % n_eval == 0:
                evaluated += 1
                assert info["clip_evaluated"]
                assert math.isfinite(info["clip_similarity"])
                if checked < 12:
                    # The wrapper scored the frame of this very step.
                    checked += 1
                    direct = client.similarity(env.render(), PROMPT)
                    assert info["clip_similarity"] == pytest.approx(
                        float(direct.similarities[0]), abs=1e-5
                    )
                    assert info["clip_reward"] == pytest.approx(float(direct.rewards[0]), abs=1e-4)
                assert info["clip_reward"] == pytest.approx(
                    5 * info["clip_similarity"] - 2, abs=1e-4
                )
            else:
                assert not info["clip_evaluated"]
                assert math.isnan(info["clip_similarity"]) and info["clip_reward"] == 0.0
            assert reward == pytest.approx(
                env_weight * info["env_reward"] + clip_weight * info["clip_reward"]
            )
            if terminated or truncated:
                env.reset()
                since_reset, episodes = 0, episodes + 1
        env.close()
    assert episodes >= 3, "random CartPole episodes are short: several resets are exercised"
    # One call per evaluated step by the wrapper, plus the test's own checks.
    calls = fresh_server.metric("reward_requests_total", rpc="Similarity", status="ok")
    assert calls == evaluated + checked
    assert evaluated >= steps // n_eval - episodes


def test_templates_and_baseline_reach_the_server(client: RewardClient) -> None:
    env = ClipReward(
        cartpole(), client, PROMPT, n_eval=1, templates="photo", baseline="a cart", alpha=0.5
    )
    env.reset(seed=1)
    _, reward, _, _, info = env.step(0)
    direct = client.similarity(
        env.render(), PROMPT, templates="photo", baseline="a cart", alpha=0.5
    )
    assert reward == pytest.approx(float(direct.rewards[0]), abs=1e-4)
    assert info["clip_similarity"] == pytest.approx(float(direct.similarities[0]), abs=1e-5)


def test_wrapper_needs_rgb_array_frames(client: RewardClient) -> None:
    with pytest.raises(ValueError, match="rgb_array"):
        ClipReward(gym.make("CartPole-v1"), client, PROMPT)
    with pytest.raises(ValueError, match="n_eval"):
        ClipReward(cartpole(), client, PROMPT, n_eval=0)


def test_frames_are_uint8_rgb(client: RewardClient) -> None:
    env = cartpole()
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
