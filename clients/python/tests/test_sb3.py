"""ClipRewardVecEnv against the real server: one Similarity call per step for all envs of a
Stable-Baselines3 VecEnv, with ClipReward's rewards and info keys.

Stable-Baselines3 needs torch (gigabytes with its CUDA libraries from PyPI), so it is not in
requirements-test.txt and these tests are skipped without it. To run them, install it beside the
test requirements (e.g. `.venv/bin/pip install stable-baselines3==2.9.2`) and run
`make test-python`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

pytest.importorskip(
    "stable_baselines3",
    reason=(
        "stable-baselines3 is not installed (it needs torch): pip install stable-baselines3==2.9.2"
    ),
)

import gymnasium as gym
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from helpers import PromptServer, cartpole
from reward_client import NotFound, RewardClient
from reward_client.gym import ClipReward
from reward_client.sb3 import ClipRewardVecEnv, TerminalFrame, make_clip_vec_env
from reward_client.testing import LocalServer, metric_sum

PROMPT = "a pole standing upright on a cart"
CLIP_KEYS = ("clip_evaluated", "env_reward", "clip_reward", "clip_similarity")


def test_all_due_frames_of_all_envs_go_in_one_call(fresh_server: LocalServer) -> None:
    num_envs, steps, n_eval = 4, 100, 5
    with RewardClient(fresh_server.address, timeout=60) as client:
        venv = make_clip_vec_env(cartpole, num_envs, client, PROMPT, seed=0, n_eval=n_eval)
        venv.reset()
        rng = np.random.default_rng(0)
        since_reset = np.zeros(num_envs, dtype=int)
        calls, frames_sent, endings = 0, 0, 0
        for _ in range(steps):
            _, rewards, dones, infos = venv.step(rng.integers(0, 2, num_envs))
            since_reset += 1
            due = (since_reset % n_eval == 0) | dones
            for i, info in enumerate(infos):
                assert info["clip_evaluated"] == due[i]
                assert ("clip_similarity" in info) == due[i]
                assert "terminal_frame" not in info
                assert rewards[i] == pytest.approx(info["clip_reward"], abs=1e-6)
            if due.any():
                calls += 1
                frames_sent += int(due.sum())
            endings += int(dones.sum())
            since_reset[dones] = 0
        venv.close()
    assert endings >= 4, "several episodes ended, each on a scored step"
    assert fresh_server.metric("reward_requests_total", rpc="Similarity", status="ok") == calls
    samples = fresh_server.metrics()
    batches = metric_sum(samples, "reward_batch_size_count", tower="vision")
    images = metric_sum(samples, "reward_batch_size_sum", tower="vision")
    # One vision batch per call, holding every env's due frame (ClipReward in each env would
    # send them one by one: batches of one image).
    assert images == frames_sent and batches == calls
    assert images > 1.2 * batches, f"{images} images in {batches} vision batches"


def test_rewards_and_infos_are_clip_rewards_in_each_env(client: RewardClient) -> None:
    num_envs, steps, n_eval = 3, 60, 4

    def single() -> gym.Env:
        return ClipReward(cartpole(), client, PROMPT, n_eval=n_eval, env_weight=0.5)

    singles = DummyVecEnv([single] * num_envs)
    singles.seed(3)
    batched = make_clip_vec_env(
        cartpole, num_envs, client, PROMPT, seed=3, n_eval=n_eval, env_weight=0.5
    )
    singles.reset()
    batched.reset()
    actions = np.random.default_rng(3).integers(0, 2, (steps, num_envs))
    ended = 0
    for t in range(steps):
        _, want_rewards, want_dones, want = singles.step(actions[t])
        _, got_rewards, got_dones, got = batched.step(actions[t])
        np.testing.assert_array_equal(got_dones, want_dones)
        np.testing.assert_allclose(got_rewards, want_rewards, atol=1e-4)
        for i in range(num_envs):
            # ClipReward renders the final frame before SB3 resets the env: equal similarities
            # on the last step show that the wrapper scored that frame too.
            assert {k for k in CLIP_KEYS if k in got[i]} == {k for k in CLIP_KEYS if k in want[i]}
            for key in CLIP_KEYS:
                if key in want[i]:
                    assert got[i][key] == pytest.approx(want[i][key], abs=1e-4), (t, i, key)
        ended += int(want_dones.sum())
    assert ended >= 2
    singles.close()
    batched.close()


def test_ppo_trains_on_the_wrapped_vec_env(client: RewardClient) -> None:
    venv = make_clip_vec_env(cartpole, 2, client, PROMPT, seed=0, n_eval=2, env_weight=1.0)
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=64)
    assert model.num_timesteps == 64
    venv.close()


def test_envs_must_render_and_keep_their_terminal_frame(client: RewardClient) -> None:
    with pytest.raises(ValueError, match="TerminalFrame"):
        ClipRewardVecEnv(DummyVecEnv([cartpole, lambda: TerminalFrame(cartpole())]), client, PROMPT)
    with pytest.raises(ValueError, match="rgb_array"):
        ClipRewardVecEnv(DummyVecEnv([lambda: gym.make("CartPole-v1")]), client, PROMPT)
    with pytest.raises(ValueError, match="n_eval"):
        make_clip_vec_env(cartpole, 1, client, PROMPT, n_eval=0)


PROMPTS = ("a pole standing upright on a cart", "a cart on a track", "a pole falling over")
"""One prompt per env: a multi-task VecEnv."""


def test_per_env_prompts_make_one_call_per_step_and_match_clip_reward(
    fresh_server: LocalServer, client: RewardClient
) -> None:
    num_envs, steps, n_eval = 3, 60, 3

    def single(prompt: str) -> Callable[[], ClipReward]:
        return lambda: ClipReward(cartpole(), client, prompt, n_eval=n_eval, env_weight=0.5)

    singles = DummyVecEnv([single(p) for p in PROMPTS])
    singles.seed(5)
    singles.reset()
    with RewardClient(fresh_server.address, timeout=60) as batched_client:
        batched = make_clip_vec_env(
            cartpole, num_envs, batched_client, list(PROMPTS), seed=5, n_eval=n_eval, env_weight=0.5
        )
        assert batched.prompts == PROMPTS
        batched.reset()
        actions = np.random.default_rng(5).integers(0, 2, (steps, num_envs))
        calls, scored, ended = 0, 0, 0
        for t in range(steps):
            if t == steps // 2:
                batched.set_prompt(0, PROMPTS[1])  # env 0 takes another task
                singles.envs[0].prompt = PROMPTS[1]
            _, want_rewards, want_dones, want = singles.step(actions[t])
            _, got_rewards, got_dones, got = batched.step(actions[t])
            np.testing.assert_array_equal(got_dones, want_dones)
            np.testing.assert_allclose(got_rewards, want_rewards, atol=1e-4)
            for i in range(num_envs):
                keys = {k for k in CLIP_KEYS if k in want[i]}
                assert {k for k in CLIP_KEYS if k in got[i]} == keys, (t, i)
                for key in keys:
                    assert got[i][key] == pytest.approx(want[i][key], abs=1e-4), (t, i, key)
            due = sum("clip_similarity" in info for info in got)
            calls += due > 0
            scored += due
            ended += int(want_dones.sum())
        batched.close()
    singles.close()
    assert ended >= 1 and scored > calls > 0
    assert fresh_server.metric("reward_requests_total", rpc="Similarity") == calls
    assert fresh_server.metric("reward_batch_size_sum", tower="vision") == scored


def test_per_env_prompts_must_number_the_envs(client: RewardClient) -> None:
    with pytest.raises(ValueError, match="prompt has 3 items but ClipRewardVecEnv has 2"):
        make_clip_vec_env(cartpole, 2, client, list(PROMPTS))


@pytest.mark.parametrize("kind", ["learned_prompt", "goal_embedding"])
def test_a_learned_prompt_or_goal_vector_scores_every_env_in_one_call(
    prompt_server: PromptServer, prompt_client: RewardClient, kind: str
) -> None:
    num_envs, steps, n_eval, name = 3, 40, 3, "red_W"
    goal: dict[str, Any] = {kind: name if kind == "learned_prompt" else prompt_server.vectors[name]}

    def single() -> gym.Env:
        # The learned prompt itself, which test_prompts.py checks against direct calls.
        return ClipReward(cartpole(), prompt_client, learned_prompt=name, n_eval=n_eval)

    singles = DummyVecEnv([single] * num_envs)
    singles.seed(7)
    singles.reset()
    batched = make_clip_vec_env(cartpole, num_envs, prompt_client, seed=7, n_eval=n_eval, **goal)
    assert batched.prompt is None and batched.prompts == ()
    batched.reset()
    server = prompt_server.server
    before = server.metric("reward_requests_total", rpc="Similarity", status="ok")
    actions = np.random.default_rng(7).integers(0, 2, (steps, num_envs))
    calls, scored = 0, 0
    for t in range(steps):
        _, want_rewards, want_dones, want = singles.step(actions[t])
        _, got_rewards, got_dones, got = batched.step(actions[t])
        np.testing.assert_array_equal(got_dones, want_dones)
        np.testing.assert_allclose(got_rewards, want_rewards, atol=1e-4)
        for i in range(num_envs):
            keys = {k for k in CLIP_KEYS if k in want[i]}
            assert {k for k in CLIP_KEYS if k in got[i]} == keys, (t, i)
            for key in keys:
                assert got[i][key] == pytest.approx(want[i][key], abs=1e-4), (t, i, key)
        due = sum("clip_similarity" in info for info in got)
        calls += due > 0
        scored += due
    batched.close()
    singles.close()
    assert scored > calls > 0
    # The singles make one call per scored frame, the VecEnv wrapper one per step.
    after = server.metric("reward_requests_total", rpc="Similarity", status="ok")
    assert after - before == scored + calls


def test_goal_kinds_are_checked(prompt_client: RewardClient) -> None:
    with pytest.raises(ValueError, match="prompt and learned_prompt are both given"):
        make_clip_vec_env(cartpole, 2, prompt_client, PROMPT, learned_prompt="red_W")
    with pytest.raises(ValueError, match="learned_prompt must be one name"):
        make_clip_vec_env(cartpole, 2, prompt_client, learned_prompt=["red_W", "red_W"])
    with pytest.raises(NotFound, match="loaded prompts"):
        make_clip_vec_env(cartpole, 2, prompt_client, learned_prompt="green_L")
