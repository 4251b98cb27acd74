"""ClipReward on a real gymnasium environment rendering rgb_array frames."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from helpers import cartpole, render
from reward_client import RewardClient
from reward_client.gym import ClipReward
from reward_client.testing import LocalServer

PROMPT = "a pole standing upright on a cart"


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
        since_reset, evaluated, episodes, checked, off_schedule = 0, 0, 0, 0, 0
        for _ in range(steps):
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            since_reset += 1
            assert info["env_reward"] == 1.0  # CartPole pays 1 a step
            ends = terminated or truncated
            if since_reset % n_eval == 0 or ends:
                evaluated += 1
                off_schedule += since_reset % n_eval != 0
                assert info["clip_evaluated"]
                assert math.isfinite(info["clip_similarity"])
                if checked < 12 or (ends and checked < 20):
                    # The wrapper scored the frame of this very step (the final one, at an end).
                    checked += 1
                    direct = client.similarity(render(env), PROMPT)
                    assert info["clip_similarity"] == pytest.approx(
                        float(direct.similarities[0]), abs=1e-5
                    )
                    assert info["clip_reward"] == pytest.approx(float(direct.rewards[0]), abs=1e-4)
                assert info["clip_reward"] == pytest.approx(
                    5 * info["clip_similarity"] - 2, abs=1e-4
                )
            else:
                assert not info["clip_evaluated"]
                assert "clip_similarity" not in info and info["clip_reward"] == 0.0
            assert not any(isinstance(v, float) and math.isnan(v) for v in info.values())
            assert reward == pytest.approx(
                env_weight * info["env_reward"] + clip_weight * info["clip_reward"]
            )
            if ends:
                env.reset()
                since_reset, episodes = 0, episodes + 1
        env.close()
    assert episodes >= 3, "random CartPole episodes are short: several resets are exercised"
    assert off_schedule >= 1, "some episode ended between n_eval steps and was scored all the same"
    # One call per evaluated step by the wrapper, plus the test's own checks.
    calls = fresh_server.metric("reward_requests_total", rpc="Similarity", status="ok")
    assert calls == evaluated + checked
    assert evaluated >= steps // n_eval


@pytest.mark.parametrize("score_episode_end", [True, False])
def test_the_step_that_ends_an_episode_is_scored_unless_asked_not_to(
    client: RewardClient, score_episode_end: bool
) -> None:
    n_eval = 5
    env = ClipReward(cartpole(), client, PROMPT, n_eval=n_eval, score_episode_end=score_episode_end)
    env.action_space.seed(3)
    endings = []
    for episode in range(6):
        env.reset(seed=100 + episode)
        length = 0
        while True:
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            length += 1
            if terminated or truncated:
                endings.append((length, info["clip_evaluated"], reward))
                break
    on_schedule = [length % n_eval == 0 for length, _, _ in endings]
    assert not all(on_schedule), "random CartPole episodes end between scored steps"
    for (length, evaluated, reward), due in zip(endings, on_schedule, strict=True):
        assert evaluated == (score_episode_end or due), (length, evaluated)
        # clip_weight 1 and env_weight 0: the reward is the final frame's CLIP reward, or 0.
        assert (reward != 0.0) == evaluated


def test_check_env_passes_and_the_spec_rebuilds_the_wrapper(client: RewardClient) -> None:
    env = ClipReward(cartpole(), client, PROMPT, n_eval=2, templates="photo", env_weight=0.5)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    messages = [str(w.message) for w in caught]
    # What plain CartPole gets too (a wrapped env, an unbounded Box): nothing about the wrapper.
    expected = ("different from the unwrapped version", "Box observation space")
    assert [m for m in messages if not any(e in m for e in expected)] == []
    assert env.spec is not None
    rebuilt = env.spec.make()
    assert isinstance(rebuilt, ClipReward)
    assert rebuilt.client is client, "the spec shares the client, it does not copy it"
    assert (rebuilt.prompt, rebuilt.n_eval, rebuilt.env_weight) == (PROMPT, 2, 0.5)
    assert rebuilt.scoring == env.scoring
    rebuilt.close()
    env.close()


def test_templates_and_baseline_reach_the_server(client: RewardClient) -> None:
    env = ClipReward(
        cartpole(), client, PROMPT, n_eval=1, templates="photo", baseline="a cart", alpha=0.5
    )
    env.reset(seed=1)
    _, reward, _, _, info = env.step(0)
    direct = client.similarity(render(env), PROMPT, templates="photo", baseline="a cart", alpha=0.5)
    assert reward == pytest.approx(float(direct.rewards[0]), abs=1e-4)
    assert info["clip_similarity"] == pytest.approx(float(direct.similarities[0]), abs=1e-5)


def test_wrapper_needs_rgb_array_frames(client: RewardClient) -> None:
    with pytest.raises(ValueError, match="rgb_array"):
        ClipReward(gym.make("CartPole-v1"), client, PROMPT)
    with pytest.raises(ValueError, match="n_eval must be at least 1, got 0"):
        ClipReward(cartpole(), client, PROMPT, n_eval=0)
    with pytest.raises(ValueError, match=r"n_eval must be an integer, got 2\.5"):
        ClipReward(cartpole(), client, PROMPT, n_eval=2.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="prompt must be a non-empty string"):
        ClipReward(cartpole(), client, " ")


def test_frames_are_uint8_rgb(client: RewardClient) -> None:
    env = cartpole()
    env.reset(seed=0)
    frame = render(env)
    assert frame.dtype == np.uint8 and frame.shape == (100, 150, 3)
