"""Stable-Baselines3: the CLIP reward for every env of a VecEnv, in one server call per step.

Wrapping each env in `ClipReward` works, but SB3's DummyVecEnv steps its envs one after another,
so each asks the server alone and the server sees batches of one image. `ClipRewardVecEnv` wraps
the VecEnv instead: after each step it gathers the due frames of all envs and sends them in one
Similarity call, which the server runs as one batch.

SB3 resets a finished env inside `step`, before a VecEnvWrapper sees the result, so the frame that
ends an episode must be rendered inside the env: wrap each env in `TerminalFrame` (it puts that
frame into `info["terminal_frame"]`), which `make_clip_vec_env` does for you:

    from reward_client.sb3 import make_clip_vec_env
    venv = make_clip_vec_env("CartPole-v1", 8, client, "a pole standing upright on a cart")

A multi-task VecEnv gives each env its own prompt (`prompt=[...]`, one per env, or
`set_prompt(i, text)` later): the due frames still go in one call, each scored against its own
env's prompt (Similarity's `texts`). Instead of a text, every env can be scored against a
learned prompt the server serves (`learned_prompt="NAME"`) or a goal vector
(`goal_embedding=vec`, e.g. `client.image_goal(pictures)`), as in `reward_client.gym.ClipReward`.

Rewards, timing (`n_eval`, `score_episode_end`) and the info keys (`clip_evaluated`,
`env_reward`, `clip_reward`, and `clip_similarity` on scored steps) are those of
`reward_client.gym.ClipReward`, in each env's info dict.

Needs `stable-baselines3` (which brings torch) and gymnasium.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

try:
    import gymnasium
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
except ImportError as e:  # pragma: no cover - depends on the installation
    raise ImportError(
        f"reward_client.sb3 needs stable-baselines3 and gymnasium ({e.name} is missing): "
        'pip install stable-baselines3 "reward-client[gym]"'
    ) from e

from ._client import RewardClient
from ._messages import GoalVector, Templates
from .gym import ClipScoring, Prompt, TerminalFrame, _frame, _VecScored, step_info

__all__ = ["ClipRewardVecEnv", "TerminalFrame", "make_clip_vec_env"]


class ClipRewardVecEnv(_VecScored, VecEnvWrapper):
    """ClipReward for a Stable-Baselines3 VecEnv: the due frames of all envs go in one call.

    Each env must be wrapped in `TerminalFrame` (see the module docstring) and render
    `rgb_array`; the constructor checks both. Frames of envs still running are rendered with
    `env_method("render")` for just the due envs, so a SubprocVecEnv renders them in its workers.
    `prompt` is one string for every env, or a sequence of `num_envs` strings, one per env (a
    multi-task VecEnv): each due frame is scored against its env's prompt, still in one call.
    `venv.prompt = [...]` replaces them, `venv.set_prompt(i, text)` sets env i's, and
    `venv.prompts` reads them. `learned_prompt="NAME"` or `goal_embedding=vec`, instead of
    `prompt`, score every env against one learned prompt or goal vector (exactly one goal kind;
    checked with the server at construction). The arguments after `prompt` are ClipReward's
    (see `reward_client.gym.ClipScoring`).
    """

    def __init__(
        self,
        venv: VecEnv,
        client: RewardClient,
        prompt: Prompt | None = None,
        n_eval: int = 5,
        env_weight: float = 0.0,
        clip_weight: float = 1.0,
        templates: Templates = None,
        baseline: str | None = None,
        alpha: float = 0.0,
        low: float | None = None,
        high: float | None = None,
        score_episode_end: bool = True,
        *,
        learned_prompt: str | None = None,
        goal_embedding: GoalVector | None = None,
    ) -> None:
        scoring = ClipScoring(
            prompt, n_eval, env_weight, clip_weight, templates, baseline, alpha, low, high,
            score_episode_end, learned_prompt, goal_embedding,
        )  # fmt: skip
        if venv.render_mode != "rgb_array":
            raise ValueError(
                "ClipRewardVecEnv needs envs made with render_mode='rgb_array', "
                f"got {venv.render_mode!r}"
            )
        unwrapped = [i for i, ok in enumerate(venv.env_is_wrapped(TerminalFrame)) if not ok]
        if unwrapped:
            raise ValueError(
                f"ClipRewardVecEnv needs every env wrapped in reward_client.sb3.TerminalFrame "
                f"(envs {unwrapped} are not): SB3 resets a finished env before the wrapper could "
                "render its last frame. Use make_clip_vec_env, or "
                "make_vec_env(..., wrapper_class=TerminalFrame)"
            )
        super().__init__(venv)
        self.client = client
        self._use_scoring(scoring, self.num_envs)
        self.steps = np.zeros(self.num_envs, dtype=np.int64)

    def reset(self) -> Any:
        """Resets every env and its step counter."""
        self.steps[:] = 0
        return self.venv.reset()

    def step_wait(self) -> tuple[Any, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Finishes the step and scores the due frames of all envs in one Similarity call."""
        obs, env_rewards, dones, infos = self.venv.step_wait()
        dones = np.asarray(dones, dtype=bool)
        self.steps += 1
        due = np.asarray(self.scoring.due(self.steps, dones), dtype=bool)
        similarity = np.zeros(self.num_envs, dtype=np.float32)
        clip_reward = np.zeros(self.num_envs, dtype=np.float32)
        index = [int(i) for i in np.flatnonzero(due)]
        if index:
            running = [i for i in index if not dones[i]]
            frames = dict(
                zip(running, self.venv.env_method("render", indices=running), strict=True)
            )
            for i in index:
                if dones[i]:
                    frames[i] = infos[i]["terminal_frame"]
            result = self.scoring.score(self.client, [_frame(frames[i]) for i in index], envs=index)
            similarity[index] = result.similarities
            clip_reward[index] = result.rewards
        env_rewards = np.asarray(env_rewards, dtype=np.float32)
        infos = list(infos)
        for i in range(self.num_envs):
            # The terminal frame has served; the info dicts are kept by SB3's buffers.
            info = {k: v for k, v in infos[i].items() if k != "terminal_frame"}
            info.update(step_info(due[i], env_rewards[i], clip_reward[i], similarity[i]))
            infos[i] = info
        self.steps[dones] = 0
        rewards = self.scoring.reward(env_rewards, clip_reward).astype(np.float32)
        return obs, rewards, dones, infos


def make_clip_vec_env(
    env_id: str | Callable[..., gymnasium.Env],
    n_envs: int,
    client: RewardClient,
    prompt: Prompt | None = None,
    *,
    seed: int | None = None,
    vec_env_cls: type[VecEnv] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    wrapper_class: Callable[[gymnasium.Env], gymnasium.Env] | None = None,
    **clip: Any,
) -> ClipRewardVecEnv:
    """SB3's `make_vec_env` with each env in `TerminalFrame` (after `wrapper_class`, if given)
    and a ClipRewardVecEnv around it; `clip` takes its keyword arguments (n_eval, env_weight,
    clip_weight, templates, learned_prompt, goal_embedding, ...). `prompt` is one string, or one
    per env (`n_envs` of them); leave it out for `learned_prompt=` or `goal_embedding=`. An
    env id is made with `render_mode="rgb_array"`; a callable `env_id` must make rgb_array envs
    itself."""

    def wrap(env: gymnasium.Env) -> gymnasium.Env:
        return TerminalFrame(wrapper_class(env) if wrapper_class else env)

    kwargs = dict(env_kwargs or {})
    if isinstance(env_id, str):
        kwargs.setdefault("render_mode", "rgb_array")
    venv = make_vec_env(
        env_id,
        n_envs=n_envs,
        seed=seed,
        vec_env_cls=vec_env_cls,
        env_kwargs=kwargs,
        wrapper_class=wrap,
    )
    return ClipRewardVecEnv(venv, client, prompt, **clip)
