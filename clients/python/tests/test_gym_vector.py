"""ClipRewardVec sends the due frames of every sub-environment in one call: the server batches them."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from reward_client import RewardClient
from reward_client.gym import ClipRewardVec
from reward_client.testing import LocalServer

PROMPT = "a pole standing upright on a cart"


def test_vector_wrapper_batches_all_due_frames(fresh_server: LocalServer) -> None:
    num_envs, steps, n_eval = 4, 100, 5
    envs = gym.make_vec(
        "CartPole-v1", num_envs=num_envs, vectorization_mode="sync", render_mode="rgb_array"
    )
    with RewardClient(fresh_server.address, timeout=60) as client:
        env = ClipRewardVec(envs, client, PROMPT, n_eval=n_eval, env_weight=1.0, clip_weight=1.0)
        env.action_space.seed(0)
        env.reset(seed=0)
        since_reset = np.zeros(num_envs, dtype=int)
        done = np.zeros(num_envs, dtype=bool)
        calls, frames_sent = 0, 0
        for _ in range(steps):
            _, rewards, terminated, truncated, infos = env.step(env.action_space.sample())
            # NEXT_STEP autoreset: a sub-env that ended last step is being reset by this one.
            since_reset = np.where(done, 0, since_reset + 1)
            due = ~done & (since_reset % n_eval == 0)
            np.testing.assert_array_equal(infos["_clip_similarity"], due)
            assert np.isfinite(infos["clip_similarity"][due]).all()
            assert np.isnan(infos["clip_similarity"][~due]).all()
            assert (infos["clip_reward"][~due] == 0).all()
            env_rewards = np.where(done, 0.0, 1.0)
            np.testing.assert_allclose(rewards, env_rewards + infos["clip_reward"], atol=1e-5)
            if due.any():
                calls += 1
                frames_sent += int(due.sum())
            done = terminated | truncated
        env.close()
    similarity_calls = fresh_server.metric("reward_requests_total", rpc="Similarity", status="ok")
    assert similarity_calls == calls, "one Similarity call per step with due frames"
    samples = fresh_server.metrics()
    batches = sum(
        s.value
        for s in samples
        if s.name == "reward_batch_size_count" and s.labels.get("tower") == "vision"
    )
    images = sum(
        s.value
        for s in samples
        if s.name == "reward_batch_size_sum" and s.labels.get("tower") == "vision"
    )
    assert images == frames_sent
    # Each call's frames go through the vision tower as one ONNX run, so runs average more than one image.
    assert batches <= calls, f"{images} images of {calls} calls ran in {batches} vision batches"
    assert frames_sent > calls and images / batches > 1
    singles = sum(
        s.value
        for s in samples
        if s.name == "reward_batch_size_bucket"
        and s.labels.get("tower") == "vision"
        and s.labels.get("le") == "1"
    )
    assert singles < batches, "the batch-size histogram shows batches of more than one image"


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
