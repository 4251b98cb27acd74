"""ClipRewardVec sends the due frames of every sub-environment in one call: the server batches
them."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from helpers import cartpole, render
from reward_client import RewardClient
from reward_client.gym import ClipReward, ClipRewardVec
from reward_client.testing import LocalServer, metric_sum

PROMPT = "a pole standing upright on a cart"


def test_vector_wrapper_batches_all_due_frames(fresh_server: LocalServer) -> None:
    num_envs, steps, n_eval = 4, 100, 5
    envs = gym.vector.SyncVectorEnv([cartpole] * num_envs)
    with RewardClient(fresh_server.address, timeout=60) as client:
        env = ClipRewardVec(envs, client, PROMPT, n_eval=n_eval, env_weight=1.0, clip_weight=1.0)
        env.action_space.seed(0)
        env.reset(seed=0)
        since_reset = np.zeros(num_envs, dtype=int)
        done = np.zeros(num_envs, dtype=bool)
        calls, frames_sent, endings = 0, 0, 0
        for _ in range(steps):
            _, rewards, terminated, truncated, infos = env.step(env.action_space.sample())
            # NEXT_STEP autoreset: a sub-env that ended last step is being reset by this one.
            since_reset = np.where(done, 0, since_reset + 1)
            ends = terminated | truncated
            # Due on the n_eval schedule, and on the step that ends an episode.
            due = ~done & ((since_reset % n_eval == 0) | ends)
            np.testing.assert_array_equal(infos.get("_clip_similarity", np.zeros(num_envs)), due)
            np.testing.assert_array_equal(infos["_clip_reward"], ~done)
            np.testing.assert_array_equal(infos["clip_evaluated"], due)
            if due.any():
                assert np.isfinite(infos["clip_similarity"][due]).all()
            assert (infos["clip_reward"][~due] == 0).all()
            env_rewards = np.where(done, 0.0, 1.0)
            np.testing.assert_allclose(infos["env_reward"], env_rewards)
            np.testing.assert_allclose(rewards, env_rewards + infos["clip_reward"], atol=1e-5)
            if due.any():
                calls += 1
                frames_sent += int(due.sum())
            endings += int(ends.sum())
            done = ends
        env.close()
    assert endings >= 4, "several episodes ended, each on a scored step"
    similarity_calls = fresh_server.metric("reward_requests_total", rpc="Similarity", status="ok")
    assert similarity_calls == calls, "one Similarity call per step with due frames"
    samples = fresh_server.metrics()
    batches = metric_sum(samples, "reward_batch_size_count", tower="vision")
    images = metric_sum(samples, "reward_batch_size_sum", tower="vision")
    assert images == frames_sent
    # Each call's frames go through the vision tower as one ONNX run, so runs average more than
    # one image.
    assert batches <= calls, f"{images} images of {calls} calls ran in {batches} vision batches"
    assert frames_sent > calls and images / batches > 1
    singles = metric_sum(samples, "reward_batch_size_bucket", tower="vision", le="1")
    assert singles < batches, "the batch-size histogram shows batches of more than one image"


def test_vector_infos_are_those_of_a_vector_of_single_env_wrappers(client: RewardClient) -> None:
    num_envs, steps, n_eval = 3, 60, 4

    def single() -> gym.Env:
        return ClipReward(cartpole(), client, PROMPT, n_eval=n_eval, env_weight=0.5)

    singles = gym.vector.SyncVectorEnv([single] * num_envs)
    batched = ClipRewardVec(
        gym.vector.SyncVectorEnv([cartpole] * num_envs),
        client,
        PROMPT,
        n_eval=n_eval,
        env_weight=0.5,
    )
    singles.reset(seed=7)
    batched.reset(seed=7)
    actions = np.random.default_rng(7).integers(0, 2, (steps, num_envs))
    keys_seen: set[str] = set()
    for t in range(steps):
        _, want_rewards, want_term, _, want = singles.step(actions[t])
        _, got_rewards, got_term, _, got = batched.step(actions[t])
        np.testing.assert_array_equal(got_term, want_term)
        assert sorted(got) == sorted(want), f"step {t}"
        for key, expected in want.items():
            assert got[key].dtype == expected.dtype, key
            if expected.dtype == bool:
                np.testing.assert_array_equal(got[key], expected, err_msg=key)
            else:
                np.testing.assert_allclose(got[key], expected, atol=1e-4, err_msg=key)
        np.testing.assert_allclose(got_rewards, want_rewards, atol=1e-4)
        keys_seen |= set(want)
    assert {"clip_similarity", "_clip_similarity", "env_reward", "_env_reward"} <= keys_seen
    assert keys_seen >= {"clip_evaluated", "_clip_evaluated", "clip_reward", "_clip_reward"}
    singles.close()
    batched.close()


def test_vector_wrapper_refuses_same_step_autoreset(client: RewardClient) -> None:
    envs = gym.make_vec(
        "CartPole-v1",
        num_envs=2,
        vectorization_mode="sync",
        render_mode="rgb_array",
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
    )
    with pytest.raises(ValueError, match="SAME_STEP"):
        ClipRewardVec(envs, client, PROMPT)


PROMPTS = ("a pole standing upright on a cart", "a cart on a track", "a pole falling over")
"""One prompt per sub-environment: a multi-task vector env."""


def test_per_env_prompts_make_one_call_per_step_and_match_clip_reward(
    fresh_server: LocalServer, client: RewardClient
) -> None:
    num_envs, steps, n_eval = 3, 45, 3
    probe = cartpole()
    probe.reset(seed=0)
    first = render(probe)
    probe.close()
    # The prompts score the same frame differently, so a wrapper that mixed them up would fail.
    alone = [float(client.similarity(first, p).similarities[0]) for p in PROMPTS]
    assert min(abs(a - b) for a, b in itertools.combinations(alone, 2)) > 1e-4, alone

    def single(prompt: str) -> Callable[[], ClipReward]:
        return lambda: ClipReward(cartpole(), client, prompt, n_eval=n_eval, env_weight=0.5)

    singles = gym.vector.SyncVectorEnv([single(p) for p in PROMPTS])
    with RewardClient(fresh_server.address, timeout=60) as batched_client:
        batched = ClipRewardVec(
            gym.vector.SyncVectorEnv([cartpole] * num_envs),
            batched_client,
            list(PROMPTS),
            n_eval=n_eval,
            env_weight=0.5,
        )
        assert batched.prompt == PROMPTS and batched.prompts == PROMPTS
        singles.reset(seed=11)
        batched.reset(seed=11)
        actions = np.random.default_rng(11).integers(0, 2, (steps, num_envs))
        calls, scored, ended = 0, 0, 0
        for t in range(steps):
            if t == steps // 2:
                # Sub-environment 1 takes another task: the next scored steps use its new prompt.
                batched.set_prompt(1, PROMPTS[2])
                single_env: Any = singles.envs[1]
                single_env.prompt = PROMPTS[2]
                assert batched.prompts == (PROMPTS[0], PROMPTS[2], PROMPTS[2])
            _, want_rewards, want_term, want_trunc, want = singles.step(actions[t])
            _, got_rewards, got_term, got_trunc, got = batched.step(actions[t])
            np.testing.assert_array_equal(got_term | got_trunc, want_term | want_trunc)
            assert sorted(got) == sorted(want), f"step {t}"
            for key, expected in want.items():
                if expected.dtype == bool:
                    np.testing.assert_array_equal(got[key], expected, err_msg=f"{key} at {t}")
                else:
                    np.testing.assert_allclose(
                        got[key], expected, atol=1e-4, err_msg=f"{key} at {t}"
                    )
            np.testing.assert_allclose(got_rewards, want_rewards, atol=1e-4)
            due = got.get("_clip_similarity", np.zeros(num_envs, dtype=bool))
            if due.any():
                calls += 1
                scored += int(due.sum())
            ended += int(np.sum(want_term | want_trunc))
        batched.close()
    singles.close()
    assert ended >= 1, "an episode ended, so the sub-environments fell out of step"
    assert scored > calls > 0, "several sub-environments were due on some steps"
    assert fresh_server.metric("reward_requests_total", rpc="Similarity") == calls
    assert fresh_server.metric("reward_requests_total", rpc="Similarity", status="ok") == calls
    assert fresh_server.metric("reward_batch_size_sum", tower="vision") == scored


def test_per_env_prompts_are_checked(client: RewardClient) -> None:
    envs = gym.vector.SyncVectorEnv([cartpole] * 2)
    with pytest.raises(ValueError, match="prompt has 3 items but ClipRewardVec has 2 sub-env"):
        ClipRewardVec(envs, client, list(PROMPTS))
    with pytest.raises(ValueError, match=r"prompt\[1\] must be a non-empty string"):
        ClipRewardVec(envs, client, [PROMPT, " "])
    with pytest.raises(ValueError, match="prompt is an empty sequence"):
        ClipRewardVec(envs, client, [])
    env = ClipRewardVec(envs, client, PROMPT)
    assert env.prompts == (PROMPT, PROMPT)
    env.set_prompt(1, "a cart on a track")
    assert env.prompt == (PROMPT, "a cart on a track")
    with pytest.raises(ValueError, match="index 2 is out of range for 2 sub-environments"):
        env.set_prompt(2, PROMPT)
    with pytest.raises(ValueError, match=r"prompt\[0\] must be a non-empty string"):
        env.set_prompt(0, "")
    with pytest.raises(ValueError, match="prompt has 1 items"):
        env.prompt = [PROMPT]
    assert env.prompt == (PROMPT, "a cart on a track"), "a refused prompt changes nothing"
    env.prompt = PROMPT  # one string again, for every sub-environment
    assert env.prompts == (PROMPT, PROMPT)
    with pytest.raises(ValueError, match="ClipReward scores one environment"):
        ClipReward(cartpole(), client, [PROMPT, PROMPT])  # type: ignore[arg-type]
    single = ClipReward(cartpole(), client, PROMPT)
    with pytest.raises(ValueError, match="ClipReward scores one environment"):
        single.prompt = [PROMPT]
    envs.close()
