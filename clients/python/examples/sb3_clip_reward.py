"""Stable-Baselines3 PPO on a gymnasium environment seen as pixels, rewarded by the reward server.

The policy sees only downsampled rendered frames, and the reward is
R = env_weight * r_env + clip_weight * R_clip, where R_clip is the server's CLIP reward for the
frame and the prompt every `--n-eval` steps (0 on the other steps): the CLIP Snake recipe on any
environment that renders rgb_array frames.

Not run in CI (it needs torch). To run it, from the repository root:

    make serve MODEL=models/clip-vit-b32          # in another shell; real CLIP, see the README
    python3 -m venv .venv-sb3
    .venv-sb3/bin/pip install "./clients/python[gym]" "stable-baselines3==2.9.2" "gymnasium[classic-control]==1.4.0"
    .venv-sb3/bin/python clients/python/examples/sb3_clip_reward.py --timesteps 20000

`models/tiny-clip` works too, but its random weights make the CLIP reward noise. CLIP rewards of
the CLIP Snake scale are mostly negative (r = 5 s - 2 with s around 0.2 to 0.3), and CartPole ends
an episode when the pole falls, so a policy paid only in CLIP reward can learn to end episodes
early: keep some of the environment's reward (the default `--env-weight 1`) when shaping.

Each sub-environment wraps its own ClipReward, so each asks the server on its own; the server
batches requests that arrive together. With a gymnasium vector env instead of SB3's, use
`reward_client.gym.ClipRewardVec`, which sends all due frames in one call.
"""

from __future__ import annotations

import argparse
from typing import Any

import gymnasium as gym
import numpy as np
from reward_client import RewardClient
from reward_client.gym import ClipReward
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env


class PixelObservation(gym.ObservationWrapper):
    """Replaces the observation with the rendered frame, downsampled to size x size (nearest)."""

    def __init__(self, env: gym.Env, size: int = 84) -> None:
        super().__init__(env)
        self.size = size
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), dtype=np.uint8)

    def observation(self, observation: Any) -> np.ndarray:
        """The current frame, resized."""
        frame = self.env.render()
        rows = np.linspace(0, frame.shape[0] - 1, self.size).astype(int)
        cols = np.linspace(0, frame.shape[1] - 1, self.size).astype(int)
        return np.ascontiguousarray(frame[rows][:, cols])


def main() -> None:
    """Trains PPO and prints the mean CLIP similarity of the last evaluated frames."""
    parser = argparse.ArgumentParser(
        description="PPO on pixels with the reward server's CLIP reward"
    )
    parser.add_argument(
        "--target", default="127.0.0.1:50051", help="reward server (host:port, list or dns:///)"
    )
    parser.add_argument("--env-id", default="CartPole-v1")
    parser.add_argument("--prompt", default="a pole standing upright on a cart")
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--n-envs", type=int, default=4)
    parser.add_argument("--n-eval", type=int, default=5, help="ask the server every N steps")
    parser.add_argument("--env-weight", type=float, default=1.0)
    parser.add_argument("--clip-weight", type=float, default=1.0)
    parser.add_argument("--templates", default="imagenet80", help="none, photo or imagenet80")
    args = parser.parse_args()

    client = RewardClient(args.target, timeout=30)
    client.wait_ready(30)
    info = client.info()
    print(f"reward server: {info.model_path} (dim {info.embedding_dim}, {info.server_version})")

    def make_env() -> gym.Env:
        env = gym.make(args.env_id, render_mode="rgb_array")
        env = ClipReward(
            env,
            client,
            args.prompt,
            n_eval=args.n_eval,
            env_weight=args.env_weight,
            clip_weight=args.clip_weight,
            templates=args.templates,
        )
        return PixelObservation(env)

    envs = make_vec_env(make_env, n_envs=args.n_envs, seed=0)
    model = PPO(
        "CnnPolicy", envs, n_steps=256, batch_size=256, learning_rate=2.5e-4, verbose=1, seed=0
    )
    model.learn(total_timesteps=args.timesteps)

    obs = envs.reset()
    similarities = []
    for _ in range(200):
        action, _ = model.predict(obs, deterministic=True)
        obs, _, _, infos = envs.step(action)
        similarities += [i["clip_similarity"] for i in infos if i.get("clip_evaluated")]
    print(f"mean CLIP similarity of the trained policy's frames: {np.mean(similarities):.4f}")
    envs.close()
    client.close()


if __name__ == "__main__":
    main()
