"""Gymnasium wrappers that replace or shape an environment's reward with the reward server's.

`ClipReward` is the CLIP Snake recipe on any environment that renders `rgb_array` frames: every
`n_eval` steps it sends the current frame and the prompt, and the step's reward becomes
R = env_weight * r_env + clip_weight * R_clip, with R_clip the server's reward on evaluated steps
and 0 on the others. `ClipRewardVec` does the same for a vector environment and sends the due
frames of all sub-environments in one call, so the server runs them as one batch
(`reward_client.sb3.ClipRewardVecEnv` is the same for a Stable-Baselines3 VecEnv). The vector
wrappers take one prompt for every sub-environment or one per sub-environment (multi-task RL:
each env its own instruction), and still make one call per scored step (Similarity's `texts`).
Instead of a text, the goal can be a learned prompt the server serves (`learned_prompt="NAME"`,
from `--prompt NAME=PATH`) or a goal vector (`goal_embedding=vec`, e.g. the image goal
`client.image_goal(pictures)`), shared by every sub-environment; exactly one goal kind.
`TrajectoryReward` buffers an episode's frames and scores the episode with a reward head when it
ends (the ScoreTrajectory RPC; the server must be started with `--head NAME=PATH`).

Timing. The CLIP Snake recipe scores the steps whose count since the last reset is a multiple of
`n_eval` and gives 0 on the others, so the frame that ends an episode is scored only when the
episode's length happens to be such a multiple (1 time in `n_eval`). With
`score_episode_end=True` (the default) the step that ends an episode (terminated or truncated) is
scored too, so every episode's final frame gets its CLIP reward; `score_episode_end=False` keeps
the recipe's exact timing. With `n_eval=1` both are the same.

Info keys, the same for the single-env and vector wrappers: `clip_evaluated` (whether the step
was scored), `env_reward` (r_env), `clip_reward` (R_clip, 0 when not scored) on every step, and
`clip_similarity` (the raw cosine) only on scored steps. The vector wrapper gives what gymnasium's
own vector envs would give for a vector of ClipReward envs: one array per key, with its `_key`
mask of the sub-environments that have it (a sub-environment being reset by NEXT_STEP autoreset
has none), and a key only when some sub-environment has it.

Needs `gymnasium` (`pip install "reward-client[gym]"`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, SupportsFloat

try:
    import gymnasium
    from gymnasium.utils import RecordConstructorArgs
    from gymnasium.vector import VectorEnv, VectorWrapper
except ImportError as e:  # pragma: no cover - depends on the installation
    raise ImportError(
        'reward_client.gym needs gymnasium: pip install "reward-client[gym]" '
        "(or pip install gymnasium)"
    ) from e
import numpy as np

from ._client import RewardClient
from ._errors import InvalidArgument
from ._messages import (
    GoalVector,
    HeadInfo,
    Similarities,
    Templates,
    check_goal_embedding,
    check_num_frames,
    check_prompt_name,
    find_head,
    find_prompt,
)
from ._trajectory import FrameBuffer

Prompt = str | Sequence[str]
"""One prompt for every environment, or (vector wrappers only) one per sub-environment, in order."""


def _prompt_items(prompt: Any) -> str | tuple[str, ...]:
    """`prompt` as a non-empty string, or as a tuple of non-empty strings (one per sub-env)."""
    if isinstance(prompt, str):
        if not prompt.strip():
            raise ValueError(f"prompt must be a non-empty string, got {prompt!r}")
        return prompt
    if isinstance(prompt, (bytes, bytearray)):
        raise ValueError(f"prompt must be a non-empty string, got {prompt!r}")
    try:
        prompts = tuple(prompt)
    except TypeError:
        raise ValueError(
            f"prompt must be a non-empty string or a sequence of them (one per sub-environment), "
            f"got {type(prompt).__name__}"
        ) from None
    if not prompts:
        raise ValueError("prompt is an empty sequence: give one prompt per sub-environment")
    for i, item in enumerate(prompts):
        if not isinstance(item, str) or not item.strip():
            raise ValueError(f"prompt[{i}] must be a non-empty string, got {item!r}")
    return prompts


def check_prompt(prompt: Any, num_envs: int | None, owner: str) -> str | tuple[str, ...]:
    """`prompt` checked for the wrapper `owner`: a non-empty string for every environment, or,
    for a vector wrapper of `num_envs` sub-environments, a sequence of `num_envs` non-empty
    strings (returned as a tuple). `num_envs=None` (a single env) takes only a string."""
    checked = _prompt_items(prompt)
    if isinstance(checked, str):
        return checked
    if num_envs is None:
        raise ValueError(
            f"prompt: {owner} scores one environment, so it takes one string, got "
            f"{len(checked)} prompts (one prompt per sub-environment is for ClipRewardVec and "
            "ClipRewardVecEnv)"
        )
    if len(checked) != num_envs:
        raise ValueError(
            f"prompt has {len(checked)} items but {owner} has {num_envs} sub-environments: give "
            "one prompt per sub-environment, in order, or one string for all"
        )
    return checked


_GOAL_ARGUMENTS = (
    "prompt (the goal text), learned_prompt (the name of a learned prompt the server serves) or "
    "goal_embedding (a goal vector, e.g. client.image_goal(pictures))"
)


def check_goal_kind(prompt: Any, learned_prompt: Any, goal_embedding: Any) -> str:
    """The one goal argument of a CLIP-reward wrapper that is not None: "prompt",
    "learned_prompt" or "goal_embedding". Raises ValueError for none or several."""
    given = [
        name
        for name, value in (
            ("prompt", prompt),
            ("learned_prompt", learned_prompt),
            ("goal_embedding", goal_embedding),
        )
        if value is not None
    ]
    if not given:
        raise ValueError(f"a CLIP-reward wrapper needs a goal: pass {_GOAL_ARGUMENTS}")
    if len(given) > 1:
        names = ", ".join(given[:-1]) + " and " + given[-1]
        both = "both" if len(given) == 2 else "all"
        raise ValueError(f"{names} are {both} given: pass exactly one goal: {_GOAL_ARGUMENTS}")
    return given[0]


def check_learned_prompt(name: Any) -> str:
    """A learned prompt's name for a wrapper, checked: one non-empty string. A sequence is
    refused: a Similarity call names one learned prompt, so every sub-environment shares it."""
    if not isinstance(name, (str, bytes, bytearray)) and isinstance(name, Sequence):
        raise ValueError(
            "learned_prompt must be one name, shared by every sub-environment (a Similarity "
            f"call scores against one learned prompt), got a {type(name).__name__}; per-env "
            "goals are text prompts (prompt=[...])"
        )
    return check_prompt_name(name, field="learned_prompt")


@dataclass(eq=False)
class ClipScoring:
    """What a CLIP-reward wrapper sends, when, and how the reward is mixed; every wrapper's
    parameters but the environment and the client (see the module docstring for the timing).

    The goal is exactly one of (ValueError for none or several):
    - `prompt`, the text frames are scored against: one string, or (vector wrappers) one per
      sub-environment, in which case a call sends each frame's own goal (`texts`);
    - `learned_prompt`, the name of a learned prompt the server serves (`--prompt NAME=PATH`;
      Similarity's `prompt`), for every sub-environment;
    - `goal_embedding`, a goal vector of the model's embedding size (a 1-D array or sequence of
      floats, normalised by the server), for every sub-environment: e.g. the image goal
      `client.image_goal(pictures)`, "look like this picture".

    `templates`, `baseline`, `alpha`, `low` and `high` are passed to `RewardClient.similarity`:
    scaling and the baseline apply to every goal, templates to text goals and the baseline. A
    step is scored when its count since the last reset is a multiple of `n_eval`, or, with
    `score_episode_end`, when it ends the episode. The step's reward is
    env_weight * r_env + clip_weight * R_clip.
    """

    prompt: Prompt | None = None
    n_eval: int = 5
    env_weight: float = 0.0
    clip_weight: float = 1.0
    templates: Templates = None
    baseline: str | None = None
    alpha: float = 0.0
    low: float | None = None
    high: float | None = None
    score_episode_end: bool = True
    learned_prompt: str | None = None
    goal_embedding: GoalVector | None = None

    def __post_init__(self) -> None:
        kind = check_goal_kind(self.prompt, self.learned_prompt, self.goal_embedding)
        if kind == "prompt":
            # A sequence becomes a tuple; its length is the vector wrapper's to check.
            self.prompt = _prompt_items(self.prompt)
        elif kind == "learned_prompt":
            self.learned_prompt = check_learned_prompt(self.learned_prompt)
        else:
            self.goal_embedding = check_goal_embedding(self.goal_embedding)
        if isinstance(self.n_eval, bool) or not isinstance(self.n_eval, (int, np.integer)):
            raise ValueError(f"n_eval must be an integer, got {self.n_eval!r}")
        if self.n_eval < 1:
            raise ValueError(f"n_eval must be at least 1, got {self.n_eval}")

    def __eq__(self, other: object) -> bool:
        """Field by field, the goal vector by value (a dataclass's own == would compare arrays
        elementwise and fail)."""
        if not isinstance(other, ClipScoring):
            return NotImplemented
        mine, theirs = vars(self), vars(other)
        vectors = mine["goal_embedding"], theirs["goal_embedding"]
        same_vector = (vectors[0] is None and vectors[1] is None) or (
            vectors[0] is not None
            and vectors[1] is not None
            and np.array_equal(vectors[0], vectors[1])
        )
        rest = [k for k in mine if k != "goal_embedding"]
        return same_vector and all(mine[k] == theirs[k] for k in rest)

    __hash__ = None  # type: ignore[assignment]  # mutable, like a dataclass with eq

    def due(self, steps: Any, done: Any) -> Any:
        """Whether a step is scored, from its count since the reset and whether it ends the
        episode (scalars, or numpy arrays for vector environments)."""
        on_schedule = np.asarray(steps) % self.n_eval == 0
        if self.score_episode_end:
            on_schedule = on_schedule | np.asarray(done, dtype=bool)
        return on_schedule if on_schedule.ndim else bool(on_schedule)

    def goals(self, envs: Sequence[int] | None = None) -> dict[str, Any]:
        """The goal arguments of a Similarity call: `prompt` for a learned prompt,
        `goal_embedding` for a goal vector, `text` for a shared prompt, or `texts`, the prompts
        of the sub-environments `envs` (one per frame) for per-env prompts."""
        if self.learned_prompt is not None:
            return {"prompt": self.learned_prompt}
        if self.goal_embedding is not None:
            return {"goal_embedding": self.goal_embedding}
        if isinstance(self.prompt, str):
            return {"text": self.prompt}
        if envs is None or self.prompt is None:
            raise ValueError("per-env prompts need the sub-environment of each frame (envs)")
        prompts = self.prompt
        for i in envs:
            if not 0 <= i < len(prompts):
                raise ValueError(f"sub-environment {i} has no prompt ({len(prompts)} prompts)")
        return {"texts": [prompts[i] for i in envs]}

    def score(
        self,
        client: RewardClient,
        frames: Sequence[np.ndarray],
        envs: Sequence[int] | None = None,
    ) -> Similarities:
        """One Similarity call for `frames` against the goal; with per-env prompts, `envs`
        gives each frame's sub-environment, and the call sends each frame's own goal."""
        return client.similarity(
            list(frames),
            **self.goals(envs),
            templates=self.templates,
            baseline=self.baseline,
            alpha=self.alpha,
            low=self.low,
            high=self.high,
        )

    def reward(self, env_reward: Any, clip_reward: Any) -> Any:
        """env_weight * r_env + clip_weight * R_clip."""
        return self.env_weight * env_reward + self.clip_weight * clip_reward


def step_info(
    evaluated: bool, env_reward: float, clip_reward: float, similarity: float
) -> dict[str, Any]:
    """The info keys a CLIP-reward wrapper adds to one environment's step (similarity only when
    the step was scored)."""
    info: dict[str, Any] = {
        "clip_evaluated": bool(evaluated),
        "env_reward": float(env_reward),
        "clip_reward": float(clip_reward),
    }
    if evaluated:
        info["clip_similarity"] = float(similarity)
    return info


class _Scored:
    """The ClipScoring fields users read or tune on a wrapper (`env.prompt = ...`), kept in one
    place: `self.scoring`."""

    scoring: ClipScoring
    client: RewardClient
    _prompt_envs: int | None = None
    """How many prompts `prompt` may hold: None for a single env (one string only)."""

    def _use_scoring(self, scoring: ClipScoring, num_envs: int | None = None) -> None:
        """Keeps `scoring` and checks its goal against this wrapper (`num_envs` sub-envs) and,
        for a learned prompt or a goal vector, against the server (see `_check_served`)."""
        self._prompt_envs = num_envs
        self.scoring = scoring
        if scoring.prompt is not None:
            self.prompt = scoring.prompt
        else:
            vector = scoring.goal_embedding
            self._check_served(
                scoring.learned_prompt, None if vector is None else np.asarray(vector)
            )

    def _check_served(self, learned_prompt: str | None, goal_embedding: np.ndarray | None) -> None:
        """Asks the server (one Info call) whether it serves `learned_prompt` (NotFound with the
        loaded names if not) and embeds in `goal_embedding`'s size (InvalidArgument if not), so
        a wrapper fails when it is made rather than at its first scored step."""
        info = self.client.info()
        if learned_prompt is not None:
            find_prompt(info, learned_prompt)
        dim = info.embedding_dim
        if goal_embedding is not None and dim and len(goal_embedding) != dim:
            raise InvalidArgument(
                f"goal_embedding has {len(goal_embedding)} values but the server's model embeds "
                f"in {dim} (info().embedding_dim)"
            )

    def _set_goal(
        self,
        prompt: Prompt | None = None,
        learned_prompt: str | None = None,
        goal_embedding: np.ndarray | None = None,
    ) -> None:
        """Makes the one goal given, already checked, the goal of the next scored steps."""
        self.scoring.prompt = prompt
        self.scoring.learned_prompt = learned_prompt
        self.scoring.goal_embedding = goal_embedding

    @property
    def prompt(self) -> Prompt | None:
        """The text frames are scored against: a string, or (vector wrappers) a tuple with one
        per sub-environment; None while the goal is a learned prompt or a goal vector. Setting
        it checks it like the constructor does and makes it the goal."""
        return self.scoring.prompt

    @prompt.setter
    def prompt(self, value: Prompt) -> None:
        self._set_goal(prompt=check_prompt(value, self._prompt_envs, type(self).__name__))

    @property
    def learned_prompt(self) -> str | None:
        """The name of the learned prompt frames are scored against (every sub-environment's),
        or None while the goal is something else. Setting it checks the name with the server
        (NotFound if it does not serve it) and makes it the goal."""
        return self.scoring.learned_prompt

    @learned_prompt.setter
    def learned_prompt(self, value: str) -> None:
        name = check_learned_prompt(value)
        self._check_served(name, None)
        self._set_goal(learned_prompt=name)

    @property
    def goal_embedding(self) -> np.ndarray | None:
        """The goal vector frames are scored against (every sub-environment's), float32 as sent,
        or None while the goal is something else. Setting it checks the vector (and its size
        with the server) and makes it the goal."""
        vector = self.scoring.goal_embedding  # checked: a float32 array (ClipScoring)
        return None if vector is None else np.asarray(vector)

    @goal_embedding.setter
    def goal_embedding(self, value: GoalVector) -> None:
        vector = check_goal_embedding(value)
        self._check_served(None, vector)
        self._set_goal(goal_embedding=vector)

    @property
    def n_eval(self) -> int:
        """Score every n_eval-th step since the reset."""
        return self.scoring.n_eval

    @n_eval.setter
    def n_eval(self, value: int) -> None:
        self.scoring.n_eval = value

    @property
    def env_weight(self) -> float:
        """Weight of the environment's own reward."""
        return self.scoring.env_weight

    @env_weight.setter
    def env_weight(self, value: float) -> None:
        self.scoring.env_weight = value

    @property
    def clip_weight(self) -> float:
        """Weight of the server's CLIP reward."""
        return self.scoring.clip_weight

    @clip_weight.setter
    def clip_weight(self, value: float) -> None:
        self.scoring.clip_weight = value


class _VecScored(_Scored):
    """_Scored for the vector wrappers, whose sub-environments may each have their own prompt."""

    @property
    def prompts(self) -> tuple[str, ...]:
        """The prompt of each sub-environment, in order (a shared prompt repeated); empty while
        the goal is a learned prompt or a goal vector."""
        prompt = self.scoring.prompt
        if prompt is None:
            return ()
        if isinstance(prompt, str):
            return (prompt,) * int(self._prompt_envs or 0)
        return tuple(prompt)

    def set_prompt(self, index: int, prompt: str) -> None:
        """Gives sub-environment `index` its own prompt (e.g. its next task, when it resets);
        the others keep theirs. The next scored step of `index` uses it."""
        count = int(self._prompt_envs or 0)
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise ValueError(f"index must be an int, got {index!r}")
        if not 0 <= index < count:
            raise ValueError(f"index {index} is out of range for {count} sub-environments")
        if not isinstance(prompt, str):
            raise ValueError(f"prompt must be a non-empty string, got {prompt!r}")
        if self.scoring.prompt is None:
            raise ValueError(
                "set_prompt gives one sub-environment its own text prompt, but the goal of every "
                "sub-environment is a learned prompt or a goal vector: set env.prompt (one "
                "string, or one per sub-environment) to score texts"
            )
        prompts = list(self.prompts)
        prompts[int(index)] = prompt
        self.prompt = prompts


def _frame(rendered: Any) -> np.ndarray:
    """A gymnasium render() result as one rgb_array frame."""
    if not isinstance(rendered, np.ndarray):
        raise TypeError(f"render() returned {type(rendered).__name__}, not an rgb_array frame")
    return rendered


def _require_rgb(render_mode: str | None, what: str) -> None:
    if render_mode != "rgb_array":
        raise ValueError(f"{what} needs render_mode='rgb_array', got {render_mode!r}")


def _rgb_only(metadata: dict[str, Any]) -> dict[str, Any]:
    """`metadata` with only the render mode a frame-scoring wrapper works in."""
    return {**metadata, "render_modes": ["rgb_array"]}


class ClipReward(_Scored, gymnasium.Wrapper, RecordConstructorArgs):
    """Reward from the server's frame-goal similarity every `n_eval` steps (and on the step
    that ends an episode, with `score_episode_end`), mixed with r_env; see ClipScoring.

    The goal is exactly one of `prompt` (a text), `learned_prompt="NAME"` (a learned prompt the
    server serves) and `goal_embedding=vec` (a goal vector, e.g. `client.image_goal(pictures)`).
    For the last two the constructor asks the server (`info()`) and raises NotFound for a
    learned prompt it does not serve, InvalidArgument for a vector of the wrong size.

    Passes gymnasium's `check_env`: its constructor arguments are recorded (`env.spec` rebuilds
    it, sharing the client), `info` holds no NaN, and it declares the one render mode it works
    in, `rgb_array`.
    """

    def __init__(
        self,
        env: gymnasium.Env,
        client: RewardClient,
        prompt: str | None = None,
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
        RecordConstructorArgs.__init__(self, client=client, **vars(scoring))
        gymnasium.Wrapper.__init__(self, env)
        _require_rgb(env.render_mode, "ClipReward")
        self.metadata = _rgb_only(env.metadata)
        self.client = client
        self._use_scoring(scoring)
        self.steps = 0

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Resets the environment and the step counter."""
        self.steps = 0
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Steps, and on a due step asks the server about the rendered frame."""
        obs, env_reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        evaluated = self.scoring.due(self.steps, terminated or truncated)
        similarity, clip_reward = 0.0, 0.0
        if evaluated:
            result = self.scoring.score(self.client, [_frame(self.env.render())])
            similarity, clip_reward = float(result.similarities[0]), float(result.rewards[0])
        info = {**info, **step_info(evaluated, float(env_reward), clip_reward, similarity)}
        reward = self.scoring.reward(float(env_reward), clip_reward)
        return obs, reward, terminated, truncated, info


def vector_info(
    live: np.ndarray,
    evaluated: np.ndarray,
    env_rewards: np.ndarray,
    clip_rewards: np.ndarray,
    similarities: np.ndarray,
) -> dict[str, Any]:
    """The info keys of a vector of CLIP-reward environments, as gymnasium's vector envs group
    single-env infos: for every key of `step_info` an array and its `_key` mask, the mask being
    the `live` sub-environments (those that took a step) that have the key; keys nobody has are
    left out."""
    live = np.asarray(live, dtype=bool)
    evaluated = np.asarray(evaluated, dtype=bool) & live
    columns = {
        "clip_evaluated": (evaluated, live),
        "env_reward": (np.asarray(env_rewards, dtype=float), live),
        "clip_reward": (np.asarray(clip_rewards, dtype=float), live),
        "clip_similarity": (np.asarray(similarities, dtype=float), evaluated),
    }
    info: dict[str, Any] = {}
    for key, (values, mask) in columns.items():
        if mask.any():
            info[key] = np.where(mask, values, np.zeros_like(values))
            info[f"_{key}"] = mask.copy()
    return info


class ClipRewardVec(_VecScored, VectorWrapper):
    """ClipReward for a vector env: all due frames of all sub-environments go in one call, and
    `infos` has ClipReward's keys with their `_key` masks (see the module docstring).

    `prompt` is one string for every sub-environment, or a sequence of `num_envs` strings, one
    per sub-environment, for a multi-task vector env: each due frame is scored against its own
    sub-environment's prompt, still in one Similarity call (`texts`), and each gets what a
    ClipReward with that prompt would get. `env.prompt = [...]` replaces them all and
    `env.set_prompt(i, text)` one (e.g. when sub-environment i starts a new task); `env.prompts`
    reads them. `learned_prompt="NAME"` or `goal_embedding=vec` (instead of `prompt`) score every
    sub-environment against one learned prompt or goal vector, checked with the server at
    construction like ClipReward's.
    """

    def __init__(
        self,
        env: VectorEnv,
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
        super().__init__(env)
        _require_rgb(env.render_mode, "ClipRewardVec")
        mode = env.metadata.get("autoreset_mode", gymnasium.vector.AutoresetMode.NEXT_STEP)
        if mode == gymnasium.vector.AutoresetMode.SAME_STEP:
            raise ValueError(
                "ClipRewardVec needs autoreset_mode NEXT_STEP or DISABLED: with SAME_STEP the "
                "terminal frame is replaced by the next episode's first frame before it can be "
                "rendered"
            )
        self.client = client
        self._use_scoring(scoring, env.num_envs)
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
        live = ~self._done
        done = np.logical_or(terminated, truncated)
        self.steps = np.where(live, self.steps + 1, 0)
        due = live & self.scoring.due(self.steps, done)
        similarity = np.zeros(self.num_envs, dtype=np.float32)
        clip_reward = np.zeros(self.num_envs, dtype=np.float32)
        if due.any():
            frames = self.env.render()
            assert frames is not None, "render_mode is rgb_array"
            index = np.flatnonzero(due)
            result = self.scoring.score(
                self.client, [_frame(frames[i]) for i in index], envs=index.tolist()
            )
            similarity[index] = result.similarities
            clip_reward[index] = result.rewards
        self._done = done
        env_rewards = np.asarray(env_rewards, dtype=np.float32)
        infos = {**infos, **vector_info(live, due, env_rewards, clip_reward, similarity)}
        rewards = self.scoring.reward(env_rewards, clip_reward).astype(np.float32)
        return obs, rewards, terminated, truncated, infos


class TerminalFrame(gymnasium.Wrapper, RecordConstructorArgs):
    """Puts the frame that ends an episode into `info["terminal_frame"]`, rendered before any
    autoreset can replace it. Stable-Baselines3's VecEnvs reset a finished env inside `step`, so
    `reward_client.sb3.ClipRewardVecEnv` needs each env wrapped in this
    (`make_vec_env(..., wrapper_class=TerminalFrame)`) to score the final frame."""

    def __init__(self, env: gymnasium.Env) -> None:
        RecordConstructorArgs.__init__(self)
        gymnasium.Wrapper.__init__(self, env)
        _require_rgb(env.render_mode, "TerminalFrame")
        self.metadata = _rgb_only(env.metadata)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Steps; on the episode's last step adds `terminal_frame` to `info`."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            info = {**info, "terminal_frame": _frame(self.env.render())}
        return obs, reward, terminated, truncated, info


class TrajectoryReward(gymnasium.Wrapper, RecordConstructorArgs):
    """Scores each finished episode with a reward head (ScoreTrajectory) from its buffered frames.

    On the step that ends an episode the reward becomes
    env_weight * r_env + trajectory_weight * R_head, with R_head the head's reward on the
    training scale (or its z-scored output with `normalized=True`); other steps give
    env_weight * r_env. `info` of the last step carries `trajectory_reward`,
    `trajectory_reward_normalized` and `trajectory_steps` (the episode indices scored).

    The constructor asks the server (`info()`) for the head: an unknown name raises NotFound.
    `num_frames` is ScoreTrajectory's: None (the default) takes the head's own number of frames,
    0 every frame, n > 0 n frames. The wrapper samples those frames itself (the server's uniform
    sampling, from bounded memory) and sends just them; "every frame" is every buffered frame,
    which is every frame of episodes up to `max_buffered_frames` long (longer ones send the
    buffer's, at its doubled stride). A server older than ScoreTrajectory reports no heads, so
    the constructor raises NotFound there too.

    Changed: `num_frames=0` used to mean the head's own number; that is now None, the default.

    Like ClipReward it passes gymnasium's `check_env` (recorded arguments, `rgb_array` only).
    """

    def __init__(
        self,
        env: gymnasium.Env,
        client: RewardClient,
        instruction: str,
        head: str = "",
        num_frames: int | None = None,
        env_weight: float = 0.0,
        trajectory_weight: float = 1.0,
        normalized: bool = False,
        max_buffered_frames: int = 64,
    ) -> None:
        RecordConstructorArgs.__init__(
            self,
            client=client,
            instruction=instruction,
            head=head,
            num_frames=num_frames,
            env_weight=env_weight,
            trajectory_weight=trajectory_weight,
            normalized=normalized,
            max_buffered_frames=max_buffered_frames,
        )
        gymnasium.Wrapper.__init__(self, env)
        _require_rgb(env.render_mode, "TrajectoryReward")
        self.metadata = _rgb_only(env.metadata)
        frames = check_num_frames(num_frames)  # InvalidArgument (a ValueError) names num_frames
        self.client = client
        self.instruction = instruction
        self.head_info: HeadInfo = find_head(client.info(), head)
        """The head's HeadInfo, as the server reported it at construction (`info().heads`)."""
        self.head = self.head_info.name
        self.num_frames: int = int(self.head_info.num_frames) if frames is None else frames
        """The frames sent per episode: the head's own N for None; 0 (from the head too) is every
        frame, the buffer's, exact up to max_buffered_frames."""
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
