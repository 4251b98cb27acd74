"""Gymnasium wrappers that replace or shape an environment's reward with the reward server's.

`ClipReward` is the CLIP Snake recipe on any environment that renders `rgb_array` frames: every
`n_eval` steps it sends the current frame and the prompt, and the step's reward becomes
R = env_weight * r_env + clip_weight * R_clip, with R_clip the server's reward on evaluated steps
and 0 on the others (`info` carries the raw similarity). `ClipRewardVec` does the same for a
vector environment and sends the due frames of all sub-environments in one call, so the server
runs them as one batch. `TrajectoryReward` buffers an episode's frames and scores the episode
with a reward head when it ends (the ScoreTrajectory RPC; the server must be started with
`--head NAME=PATH`).

Needs `gymnasium` (`pip install "reward-client[gym]"`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium.vector import VectorEnv, VectorWrapper

from .client import RewardClient
from .messages import Similarities, Templates, find_head
from .trajectory import FrameBuffer


@dataclass(frozen=True)
class _Query:
    """How a wrapper asks the server about its frames (everything but the client and prompt)."""

    templates: Templates
    baseline: str | None
    alpha: float
    low: float | None
    high: float | None

    def __call__(
        self, client: RewardClient, frames: Sequence[np.ndarray], prompt: str
    ) -> Similarities:
        return client.similarity(
            list(frames),
            prompt,
            templates=self.templates,
            baseline=self.baseline,
            alpha=self.alpha,
            low=self.low,
            high=self.high,
        )


def _frame(rendered: Any) -> np.ndarray:
    """A gymnasium render() result as one rgb_array frame."""
    if not isinstance(rendered, np.ndarray):
        raise TypeError(f"render() returned {type(rendered).__name__}, not an rgb_array frame")
    return rendered


def _require_rgb(render_mode: str | None, what: str) -> None:
    if render_mode != "rgb_array":
        raise ValueError(f"{what} needs render_mode='rgb_array', got {render_mode!r}")


def _require_n_eval(n_eval: int) -> None:
    if n_eval < 1:
        raise ValueError(f"n_eval must be at least 1, got {n_eval}")


class ClipReward(gymnasium.Wrapper):
    """Reward from the server's frame-prompt similarity every `n_eval` steps, mixed with r_env."""

    def __init__(
        self,
        env: gymnasium.Env,
        client: RewardClient,
        prompt: str,
        n_eval: int = 5,
        env_weight: float = 0.0,
        clip_weight: float = 1.0,
        templates: Templates = None,
        baseline: str | None = None,
        alpha: float = 0.0,
        low: float | None = None,
        high: float | None = None,
    ) -> None:
        super().__init__(env)
        _require_rgb(env.render_mode, "ClipReward")
        _require_n_eval(n_eval)
        self.client = client
        self.prompt = prompt
        self.n_eval = n_eval
        self.env_weight = env_weight
        self.clip_weight = clip_weight
        self._query = _Query(templates, baseline, alpha, low, high)
        self.steps = 0

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Resets the environment and the step counter."""
        self.steps = 0
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Steps, and on every n_eval-th step asks the server about the rendered frame."""
        obs, env_reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        evaluated = self.steps % self.n_eval == 0
        similarity, clip_reward = float("nan"), 0.0
        if evaluated:
            result = self._query(self.client, [_frame(self.env.render())], self.prompt)
            similarity, clip_reward = float(result.similarities[0]), float(result.rewards[0])
        info = dict(info)
        info.update(
            clip_evaluated=evaluated,
            clip_similarity=similarity,
            clip_reward=clip_reward,
            env_reward=float(env_reward),
        )
        reward = self.env_weight * float(env_reward) + self.clip_weight * clip_reward
        return obs, reward, terminated, truncated, info


class ClipRewardVec(VectorWrapper):
    """ClipReward for a vector env: all due frames of all sub-environments go in one call."""

    def __init__(
        self,
        env: VectorEnv,
        client: RewardClient,
        prompt: str,
        n_eval: int = 5,
        env_weight: float = 0.0,
        clip_weight: float = 1.0,
        templates: Templates = None,
        baseline: str | None = None,
        alpha: float = 0.0,
        low: float | None = None,
        high: float | None = None,
    ) -> None:
        super().__init__(env)
        _require_rgb(env.render_mode, "ClipRewardVec")
        _require_n_eval(n_eval)
        mode = env.metadata.get("autoreset_mode", gymnasium.vector.AutoresetMode.NEXT_STEP)
        if mode == gymnasium.vector.AutoresetMode.SAME_STEP:
            raise ValueError(
                "ClipRewardVec needs autoreset_mode NEXT_STEP or DISABLED: with SAME_STEP the "
                "terminal frame is replaced by the next episode's first frame before it can be rendered"
            )
        self.client = client
        self.prompt = prompt
        self.n_eval = n_eval
        self.env_weight = env_weight
        self.clip_weight = clip_weight
        self._query = _Query(templates, baseline, alpha, low, high)
        self.steps = np.zeros(env.num_envs, dtype=np.int64)
        self._done = np.zeros(env.num_envs, dtype=bool)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Resets every sub-environment and its step counter."""
        self.steps[:] = 0
        self._done[:] = False
        return self.env.reset(**kwargs)

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Steps all sub-environments and scores the due frames in one Similarity call."""
        obs, env_rewards, terminated, truncated, infos = self.env.step(actions)
        # Under NEXT_STEP autoreset, a sub-env that ended last step was reset by this one: its
        # counter restarts and this step (no real transition) is not evaluated.
        resetting = self._done
        self.steps = np.where(resetting, 0, self.steps + 1)
        due = ~resetting & (self.steps % self.n_eval == 0)
        similarity = np.full(self.num_envs, np.nan, dtype=np.float32)
        clip_reward = np.zeros(self.num_envs, dtype=np.float32)
        if due.any():
            frames = self.env.render()
            assert frames is not None, "render_mode is rgb_array"
            index = np.flatnonzero(due)
            result = self._query(self.client, [_frame(frames[i]) for i in index], self.prompt)
            similarity[index] = result.similarities
            clip_reward[index] = result.rewards
        self._done = np.logical_or(terminated, truncated)
        infos = dict(infos)
        infos.update(clip_similarity=similarity, _clip_similarity=due, clip_reward=clip_reward)
        rewards = (
            self.env_weight * np.asarray(env_rewards, dtype=np.float32)
            + self.clip_weight * clip_reward
        )
        return obs, rewards, terminated, truncated, infos


class TrajectoryReward(gymnasium.Wrapper):
    """Scores each finished episode with a reward head (ScoreTrajectory) from its buffered frames.

    On the step that ends an episode the reward becomes
    env_weight * r_env + trajectory_weight * R_head, with R_head the head's reward on the
    training scale (or its z-scored output with `normalized=True`); other steps give
    env_weight * r_env. `info` of the last step carries `trajectory_reward`,
    `trajectory_reward_normalized` and `trajectory_steps` (the episode indices scored).

    The constructor asks the server (`info()`) for the head: an unknown name raises NotFound, and
    `num_frames=0` takes the head's own number of frames. The wrapper samples those frames itself
    (the server's uniform sampling, from bounded memory) and sends just them. A server older than
    ScoreTrajectory reports no heads, so the constructor raises NotFound there too.
    """

    def __init__(
        self,
        env: gymnasium.Env,
        client: RewardClient,
        instruction: str,
        head: str = "",
        num_frames: int = 0,
        env_weight: float = 0.0,
        trajectory_weight: float = 1.0,
        normalized: bool = False,
        max_buffered_frames: int = 64,
    ) -> None:
        super().__init__(env)
        _require_rgb(env.render_mode, "TrajectoryReward")
        if num_frames < 0:
            raise ValueError(f"num_frames must be 0 (the head's own) or more, got {num_frames}")
        self.client = client
        self.instruction = instruction
        self.head_info = find_head(client.info(), head)
        self.head = self.head_info.name
        # 0 (from the head too) means every frame: the buffer's, exact up to max_buffered_frames.
        self.num_frames = num_frames or int(self.head_info.num_frames)
        self.env_weight = env_weight
        self.trajectory_weight = trajectory_weight
        self.normalized = normalized
        self.frames = FrameBuffer(max_buffered_frames)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Resets the environment and starts a new trajectory with its first frame."""
        result = self.env.reset(**kwargs)
        self.frames.clear()
        self.frames.push(_frame(self.env.render()))
        return result

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Steps and buffers the frame; at the episode's end adds the head's reward."""
        obs, env_reward, terminated, truncated, info = self.env.step(action)
        self.frames.push(_frame(self.env.render()))
        reward = self.env_weight * float(env_reward)
        if terminated or truncated:
            if self.num_frames:
                steps, frames = self.frames.select(self.num_frames)
            else:
                steps, frames = self.frames.held()
            # The frames sent are the sample already, so the server takes each of them once.
            scores = self.client.score_trajectory(
                [(frames, self.instruction)], head=self.head, num_frames=len(frames)
            )
            head_reward = float((scores.normalized if self.normalized else scores.rewards)[0])
            info = dict(info)
            info.update(
                trajectory_reward=float(scores.rewards[0]),
                trajectory_reward_normalized=float(scores.normalized[0]),
                trajectory_steps=steps,
            )
            reward += self.trajectory_weight * head_reward
        return obs, reward, terminated, truncated, info
