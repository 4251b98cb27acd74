"""Learned prompts (`prompt=`), goal vectors (`goal_embedding=`) and image goals, against a real
server started with `--prompt NAME=PATH` on files the tests write for tiny-clip."""

from __future__ import annotations

import asyncio
import hashlib
from typing import Any

import grpc
import gymnasium as gym
import numpy as np
import pytest

from helpers import (
    LEARNED_PROMPTS,
    PromptServer,
    cartpole,
    frames,
    normalize,
    render,
    vlm_rm_reward,
)
from reward_client import (
    NO_RETRY,
    InvalidArgument,
    NotFound,
    PromptInfo,
    RewardClient,
    Similarities,
)
from reward_client.aio import AsyncRewardClient
from reward_client.gym import ClipReward, ClipRewardVec
from reward_client.testing import free_port

TOL = 1e-5
NAME = "red_W"
OTHER = "blue_circle"
PROMPT = "a pole standing upright on a cart"


def stored(prompt_server: PromptServer, name: str = NAME) -> np.ndarray:
    """The learned prompt's vector as the server scores with it: the file's, normalised."""
    return normalize(prompt_server.vectors[name].astype(np.float64))


def test_a_learned_prompt_scores_the_cosine_with_its_stored_vector(
    prompt_server: PromptServer, prompt_client: RewardClient
) -> None:
    batch = frames(5, seed=21)
    images = prompt_client.embed(batch).images
    for name in LEARNED_PROMPTS:
        got = prompt_client.similarity(batch, prompt=name)
        expected = images @ stored(prompt_server, name)
        assert got.similarities.shape == (5,) and got.similarities.dtype == np.float32
        np.testing.assert_allclose(got.similarities, expected, atol=TOL)
        np.testing.assert_allclose(got.rewards, (expected - 0.2) / 0.2 - 1, atol=1e-4)
    scaled = prompt_client.similarity(batch, prompt=NAME, low=0.0, high=0.5)
    np.testing.assert_allclose(scaled.rewards, images @ stored(prompt_server) / 0.5 - 1, atol=1e-4)
    # The two prompts are different goals.
    other = prompt_client.similarity(batch, prompt=OTHER).similarities
    assert not np.allclose(other, prompt_client.similarity(batch, prompt=NAME).similarities)


def test_a_goal_vector_equals_the_learned_prompt_holding_it(
    prompt_server: PromptServer, prompt_client: RewardClient
) -> None:
    batch = frames(4, seed=22)
    learned = prompt_client.similarity(batch, prompt=NAME, low=0.1, high=0.3)
    raw = prompt_server.vectors[NAME]  # not normalised: the server normalises it
    for vector in (raw, raw.astype(np.float64) * 7, [float(x) for x in raw]):
        given = prompt_client.similarity(batch, goal_embedding=vector, low=0.1, high=0.3)
        np.testing.assert_allclose(given.similarities, learned.similarities, atol=TOL)
        np.testing.assert_allclose(given.rewards, learned.rewards, atol=1e-4)
    images = prompt_client.embed(batch).images
    np.testing.assert_allclose(learned.similarities, images @ stored(prompt_server), atol=TOL)


def test_templates_apply_only_to_the_baseline(
    prompt_server: PromptServer, prompt_client: RewardClient
) -> None:
    batch = frames(3, seed=23)
    plain = prompt_client.similarity(batch, prompt=NAME)
    # A learned prompt and a goal vector are embeddings already: templates leave them alone.
    goals: list[dict[str, Any]] = [
        {"prompt": NAME},
        {"goal_embedding": prompt_server.vectors[NAME]},
    ]
    for goal_kind in goals:
        templated = prompt_client.similarity(batch, templates="imagenet80", **goal_kind)
        np.testing.assert_allclose(templated.similarities, plain.similarities, atol=TOL)
    # ...but the baseline text is embedded under the request's templates.
    e = prompt_client.embed(batch, ["pole", "a photo of a pole."])
    goal = stored(prompt_server)
    for templates, baseline in ((None, e.texts[0]), ("photo", e.texts[1])):
        for kind in goals:
            got = prompt_client.similarity(
                batch, templates=templates, baseline="pole", alpha=0.5, **kind
            )
            expected = vlm_rm_reward(e.images, goal, baseline, 0.5)
            np.testing.assert_allclose(got.rewards, expected, atol=1e-4)
            np.testing.assert_allclose(got.similarities, e.images @ goal, atol=TOL)


def test_an_unknown_prompt_is_not_found_naming_the_loaded_ones(
    prompt_client: RewardClient, client: RewardClient
) -> None:
    with pytest.raises(NotFound) as caught:
        prompt_client.similarity(frames(1), prompt="green_L")
    error = caught.value
    assert error.code == grpc.StatusCode.NOT_FOUND and isinstance(error, LookupError)
    assert "green_L" in error.message
    assert NAME in error.message and OTHER in error.message, error.message
    # A server started without --prompt answers the same way.
    with pytest.raises(NotFound):
        client.similarity(frames(1), prompt=NAME)


def test_info_lists_the_learned_prompts(
    prompt_server: PromptServer, prompt_client: RewardClient, client: RewardClient
) -> None:
    prompts = {p.name: p for p in prompt_client.info().prompts}
    assert sorted(prompts) == sorted(LEARNED_PROMPTS)
    assert all(isinstance(p, PromptInfo) for p in prompts.values())
    for name, (goal, m, k) in LEARNED_PROMPTS.items():
        info, path = prompts[name], prompt_server.paths[name]
        assert info.path.endswith(path.name)
        assert (info.goal, info.context_vectors, info.references) == (goal, m, k)
        assert info.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert client.info().prompts == ()


@pytest.mark.parametrize(
    ("goals", "message"),
    [
        ({"text": "a pole", "prompt": NAME}, "text and prompt are both given"),
        ({"texts": ["a", "b"], "prompt": NAME}, "texts and prompt are both given"),
        ({"prompt": NAME, "goal_embedding": [1.0]}, "prompt and goal_embedding are both given"),
        ({"text": "a pole", "goal_embedding": [1.0]}, "text and goal_embedding are both given"),
        (
            {"text": "a", "texts": ["a", "b"], "prompt": NAME, "goal_embedding": [1.0]},
            "text, texts, prompt and goal_embedding are all given",
        ),
        ({}, "similarity needs a goal: pass text .* prompt .* or goal_embedding"),
        ({"prompt": ""}, "prompt is empty"),
        ({"prompt": 3}, "prompt must be the name of a learned prompt \\(a str\\), got int"),
        ({"goal_embedding": []}, "goal_embedding is empty"),
        ({"goal_embedding": np.ones((2, 32))}, r"1-D vector, got an array of shape \(2, 32\)"),
        ({"goal_embedding": np.float32(1.0)}, r"1-D vector, got an array of shape \(\)"),
        ({"goal_embedding": [1.0, float("nan")]}, r"goal_embedding\[1\] is nan, not finite"),
        ({"goal_embedding": [float("-inf"), 1.0]}, r"goal_embedding\[0\] is -inf, not finite"),
        ({"goal_embedding": [1.0, 1e39]}, r"goal_embedding\[1\] is 1e\+39, not finite in float32"),
        ({"goal_embedding": "0.5 0.5"}, "goal_embedding must be a 1-D vector of floats, got str"),
        ({"goal_embedding": ["a", "b"]}, "goal_embedding must be a 1-D vector of floats"),
        ({"goal_embedding": [True, False]}, "got an array of bool"),
    ],
    ids=[
        "text-prompt", "texts-prompt", "prompt-vector", "text-vector", "all-four", "none",
        "empty-prompt", "int-prompt", "empty-vector", "matrix", "scalar", "nan", "inf",
        "float32-overflow", "str-vector", "strings", "bools",
    ],
)  # fmt: skip
def test_goal_arguments_are_checked_before_sending(goals: dict[str, Any], message: str) -> None:
    # Nothing listens on the port: an error other than InvalidArgument would mean it was sent.
    with RewardClient(f"127.0.0.1:{free_port()}", timeout=5, retry=NO_RETRY) as c:
        with pytest.raises(InvalidArgument, match=message) as caught:
            c.similarity(frames(2), **goals)
        assert caught.value.code == grpc.StatusCode.INVALID_ARGUMENT
        with pytest.raises(InvalidArgument, match="image_goal needs at least one image"):
            c.image_goal([])


@pytest.mark.parametrize(
    ("vector", "message"),
    [
        (np.ones(31), "goal_embedding has 31 values but this model's embeddings have 32"),
        (np.zeros(32), "goal_embedding is all zeros"),
    ],
    ids=["wrong-size", "zeros"],
)
def test_the_server_refuses_goal_vectors_that_do_not_fit(
    client: RewardClient, vector: np.ndarray, message: str
) -> None:
    with pytest.raises(InvalidArgument) as caught:
        client.similarity(frames(1), goal_embedding=vector)
    assert caught.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert message in caught.value.message


def test_image_goal_is_the_normalised_mean_of_the_embeddings(client: RewardClient) -> None:
    references = frames(4, seed=24)
    goal = client.image_goal(references)
    assert goal.shape == (32,) and goal.dtype == np.float32
    embedded = client.embed(references).images
    np.testing.assert_allclose(goal, normalize(embedded.astype(np.float64).mean(axis=0)), atol=TOL)
    assert np.linalg.norm(goal) == pytest.approx(1.0, abs=TOL)
    # One picture's goal is its embedding; and the goal scores frames by cosine.
    np.testing.assert_allclose(client.image_goal(references[2]), embedded[2], atol=TOL)
    batch = frames(3, seed=25)
    scored = client.similarity(batch, goal_embedding=goal)
    np.testing.assert_allclose(scored.similarities, client.embed(batch).images @ goal, atol=TOL)
    # A reference scores highest against a goal made of itself.
    own = client.similarity(references[:1], goal_embedding=client.image_goal(references[0]))
    assert own.similarities[0] == pytest.approx(1.0, abs=1e-4)


def test_the_async_client_takes_the_same_goals(
    prompt_server: PromptServer, prompt_client: RewardClient
) -> None:
    batch = frames(3, seed=26)

    async def calls() -> tuple[Similarities, Similarities, np.ndarray]:
        async with AsyncRewardClient(prompt_server.server.address) as c:
            learned = await c.similarity(batch, prompt=NAME)
            given = await c.similarity(batch, goal_embedding=prompt_server.vectors[NAME])
            goal = await c.image_goal(batch)
            with pytest.raises(NotFound, match=OTHER):
                await c.similarity(batch, prompt="nope")
            with pytest.raises(InvalidArgument, match="prompt and goal_embedding are both"):
                await c.similarity(batch, prompt=NAME, goal_embedding=goal)
            return learned, given, goal

    learned, given, goal = asyncio.run(calls())
    expected = prompt_client.similarity(batch, prompt=NAME)
    np.testing.assert_allclose(learned.similarities, expected.similarities, atol=TOL)
    np.testing.assert_allclose(given.similarities, expected.similarities, atol=TOL)
    np.testing.assert_allclose(goal, prompt_client.image_goal(batch), atol=TOL)


GOAL_KINDS = ["learned_prompt", "goal_embedding"]


def wrapper_goal(kind: str, prompt_server: PromptServer) -> dict[str, Any]:
    """The wrapper argument scoring against NAME's vector, as a learned prompt or a goal vector."""
    if kind == "learned_prompt":
        return {"learned_prompt": NAME}
    return {"goal_embedding": prompt_server.vectors[NAME]}


@pytest.mark.parametrize("kind", GOAL_KINDS)
def test_clip_reward_with_a_learned_prompt_or_goal_vector_gives_the_direct_calls_rewards(
    prompt_server: PromptServer, prompt_client: RewardClient, kind: str
) -> None:
    env = ClipReward(
        cartpole(), prompt_client, n_eval=2, env_weight=0.5, low=0.0, high=0.5,
        **wrapper_goal(kind, prompt_server),
    )  # fmt: skip
    assert env.prompt is None
    env.action_space.seed(5)
    env.reset(seed=5)
    scored, similarities = 0, set()
    for _ in range(24):
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        if info["clip_evaluated"]:
            scored += 1
            # Both kinds score against the learned prompt's vector.
            direct = prompt_client.similarity(render(env), prompt=NAME, low=0.0, high=0.5)
            assert info["clip_similarity"] == pytest.approx(float(direct.similarities[0]), abs=TOL)
            assert info["clip_reward"] == pytest.approx(float(direct.rewards[0]), abs=1e-4)
            similarities.add(round(info["clip_similarity"], 6))
        assert reward == pytest.approx(0.5 * info["env_reward"] + info["clip_reward"])
        if terminated or truncated:
            env.reset()
    assert scored >= 10 and len(similarities) > 1, "several different frames were scored"
    assert env.spec is not None
    rebuilt: Any = env.spec.make()
    assert rebuilt.scoring == env.scoring and rebuilt.client is prompt_client
    rebuilt.close()
    env.close()


@pytest.mark.parametrize("kind", GOAL_KINDS)
def test_clip_reward_vec_scores_every_env_against_one_goal_in_one_call(
    prompt_server: PromptServer, prompt_client: RewardClient, kind: str
) -> None:
    num_envs, steps, n_eval = 3, 30, 2
    env = ClipRewardVec(
        gym.vector.SyncVectorEnv([cartpole] * num_envs), prompt_client, n_eval=n_eval,
        **wrapper_goal(kind, prompt_server),
    )  # fmt: skip
    assert env.prompts == ()
    server = prompt_server.server
    before = server.metric("reward_requests_total", rpc="Similarity", status="ok")
    env.reset(seed=9)
    actions = np.random.default_rng(9).integers(0, 2, (steps, num_envs))
    calls, scored, checks = 0, 0, 0
    for t in range(steps):
        _, rewards, _, _, infos = env.step(actions[t])
        due = infos.get("_clip_similarity", np.zeros(num_envs, dtype=bool))
        if due.any():
            calls, scored = calls + 1, scored + int(due.sum())
            if not due.all() or checks < 4:
                # Render the sub-environments' frames again and score them directly.
                rendered: Any = env.env.render()  # one frame per sub-environment
                index = np.flatnonzero(due)
                direct = prompt_client.similarity([rendered[i] for i in index], prompt=NAME)
                checks += 1
                np.testing.assert_allclose(
                    infos["clip_similarity"][index], direct.similarities, atol=TOL, err_msg=str(t)
                )
                np.testing.assert_allclose(rewards[index], direct.rewards, atol=1e-4)
    env.close()
    assert scored > calls >= 10, "several sub-environments were due on the same steps"
    after = server.metric("reward_requests_total", rpc="Similarity", status="ok")
    assert after - before == calls + checks, "one Similarity call per step with due frames"


def test_wrapper_goals_are_checked(
    prompt_server: PromptServer, prompt_client: RewardClient, client: RewardClient
) -> None:
    vector = prompt_server.vectors[NAME]
    needs = "needs a goal: pass prompt .* learned_prompt .* goal_embedding"
    with pytest.raises(ValueError, match=needs):
        ClipReward(cartpole(), prompt_client)
    with pytest.raises(ValueError, match="prompt and learned_prompt are both given"):
        ClipReward(cartpole(), prompt_client, PROMPT, learned_prompt=NAME)
    with pytest.raises(ValueError, match="learned_prompt and goal_embedding are both given"):
        ClipReward(cartpole(), prompt_client, learned_prompt=NAME, goal_embedding=vector)
    with pytest.raises(ValueError, match="prompt, learned_prompt and goal_embedding are all given"):
        ClipReward(cartpole(), prompt_client, PROMPT, learned_prompt=NAME, goal_embedding=vector)
    with pytest.raises(ValueError, match="learned_prompt is empty"):
        ClipReward(cartpole(), prompt_client, learned_prompt="")
    with pytest.raises(ValueError, match="goal_embedding must be a 1-D vector"):
        ClipReward(cartpole(), prompt_client, goal_embedding=np.stack([vector, vector]))
    envs = gym.vector.SyncVectorEnv([cartpole] * 2)
    with pytest.raises(ValueError, match="learned_prompt must be one name, shared by every"):
        ClipRewardVec(envs, prompt_client, learned_prompt=[NAME, OTHER])  # type: ignore[arg-type]
    # The server is asked at construction, not at the first scored step.
    unknown = f"no learned prompt named 'green_L'; loaded prompts: .*{NAME}"
    with pytest.raises(NotFound, match=unknown):
        ClipRewardVec(envs, prompt_client, learned_prompt="green_L")
    with pytest.raises(NotFound, match=r"the server serves none .*--prompt NAME=PATH"):
        ClipReward(cartpole(), client, learned_prompt=NAME)
    size = "goal_embedding has 31 values but the server's model embeds in 32"
    with pytest.raises(InvalidArgument, match=size):
        ClipReward(cartpole(), prompt_client, goal_embedding=vector[:31])
    # One goal kind at a time: setting one replaces the other.
    env = ClipRewardVec(envs, prompt_client, learned_prompt=NAME)
    assert (env.prompt, env.learned_prompt, env.goal_embedding) == (None, NAME, None)
    with pytest.raises(ValueError, match="set_prompt gives one sub-environment its own text"):
        env.set_prompt(0, PROMPT)
    env.goal_embedding = vector
    np.testing.assert_array_equal(env.goal_embedding, vector)
    assert env.learned_prompt is None
    assert env.scoring.goals()["goal_embedding"] is env.goal_embedding
    with pytest.raises(NotFound):
        env.learned_prompt = "green_L"
    assert env.learned_prompt is None, "a refused goal changes nothing"
    assert env.goal_embedding is not None
    env.prompt = [PROMPT, "a cart on a track"]
    assert env.learned_prompt is None and env.goal_embedding is None
    assert env.prompts == (PROMPT, "a cart on a track")
    env.learned_prompt = OTHER
    assert env.prompt is None and env.scoring.goals() == {"prompt": OTHER}
    envs.close()
