"""Stable-Baselines3 PPO on a gymnasium environment seen as pixels, rewarded by the reward server.

The policy sees only downsampled rendered frames, and the reward is
R = env_weight * r_env + clip_weight * R_clip, where R_clip is the server's CLIP reward for the
frame and the prompt every `--n-eval` steps (0 on the other steps): the CLIP Snake recipe on any
environment that renders rgb_array frames.

Not run in CI (it needs torch). To run it, from the repository root:

    make serve MODEL=models/clip-vit-b32          # in another shell; real CLIP, see the README
    python3 -m venv .venv-sb3
    .venv-sb3/bin/pip install "./clients/python[gym]" "stable-baselines3==2.9.2" \
        "gymnasium[classic-control]==1.4.0"
    .venv-sb3/bin/python clients/python/examples/sb3_clip_reward.py --timesteps 20000

`models/tiny-clip` works too, but its random weights make the CLIP reward noise. CLIP rewards of
the CLIP Snake scale are mostly negative (r = 5 s - 2 with s around 0.2 to 0.3), and CartPole ends
an episode when the pole falls, so a policy paid only in CLIP reward can learn to end episodes
early: keep some of the environment's reward (the default `--env-weight 1`) when shaping.

The VecEnv is wrapped in `reward_client.sb3.ClipRewardVecEnv` (made by `make_clip_vec_env`),
which sends the due frames of all sub-environments in one Similarity call per step, so the server
runs them as one batch. (Wrapping each sub-environment in `ClipReward` instead makes SB3's
DummyVecEnv ask the server once per env, one image at a time.) At the end the example prints the
server's mean vision batch size during training, from its Prometheus metrics (`--metrics-url`).
SB3's `ep_rew_mean` is the environment's own return: its Monitor sits inside the reward wrapper.
With a gymnasium vector env instead of SB3's, use `reward_client.gym.ClipRewardVec`.
"""

from __future__ import annotations

import argparse
import urllib.request
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3 import PPO

from reward_client import RewardClient
from reward_client.sb3 import make_clip_vec_env
from reward_client.testing import metric_sum, parse_metrics


class PixelObservation(gym.ObservationWrapper):
    """Replaces the observation with the rendered frame, downsampled to size x size (nearest)."""

    def __init__(self, env: gym.Env, size: int = 84) -> None:
        super().__init__(env)
        self.size = size
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), dtype=np.uint8)

    def observation(self, observation: Any) -> np.ndarray:
        """The current frame, resized."""
        frame = self.env.render()
        assert isinstance(frame, np.ndarray), "the env must render rgb_array frames"
        rows = np.linspace(0, frame.shape[0] - 1, self.size).astype(int)
        cols = np.linspace(0, frame.shape[1] - 1, self.size).astype(int)
        return np.ascontiguousarray(frame[rows][:, cols])


def main() -> None:
    """Trains PPO, then prints the server's mean batch size and the mean CLIP similarity of the
    trained policy's evaluated frames."""
    parser = argparse.ArgumentParser(
        description="PPO on pixels with the reward server's CLIP reward"
    )
    parser.add_argument(
        "--target",
        default="127.0.0.1:50051",
        help="reward server: host:port, http:// or https:// URL, list, or dns:/// name",
    )
    parser.add_argument("--tls-ca", default=None, help="PEM CA of a TLS server (implies TLS)")
    parser.add_argument(
        "--tenant",
        default=None,
        help="this job's tenant on a shared server (default: REWARD_TENANT, else none)",
    )
    parser.add_argument("--env-id", default="CartPole-v1")
    parser.add_argument("--prompt", default="a pole standing upright on a cart")
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--n-envs", type=int, default=4)
    parser.add_argument("--n-eval", type=int, default=5, help="ask the server every N steps")
    parser.add_argument("--env-weight", type=float, default=1.0)
    parser.add_argument("--clip-weight", type=float, default=1.0)
    parser.add_argument("--templates", default="imagenet80", help="none, photo or imagenet80")
    parser.add_argument(
        "--metrics-url",
        default="http://127.0.0.1:9464/metrics",
        help="the server's Prometheus metrics, for its mean batch size ('' to skip)",
    )
    args = parser.parse_args()

    # The API key, if the server wants one, comes from REWARD_API_KEY.
    client = RewardClient(
        args.target, timeout=30, root_certificates=args.tls_ca, tenant=args.tenant
    )
    client.wait_ready(30)
    info = client.info()
    print(f"reward server: {info.model_path} (dim {info.embedding_dim}, {info.server_version})")

    def vision_batches() -> tuple[float, float]:
        """(batches, images) the server's vision tower has run so far."""
        if not args.metrics_url:
            return 0.0, 0.0
        with urllib.request.urlopen(args.metrics_url, timeout=10) as response:
            samples = parse_metrics(response.read().decode())
        return (
            metric_sum(samples, "reward_batch_size_count", tower="vision"),
            metric_sum(samples, "reward_batch_size_sum", tower="vision"),
        )

    # Every sub-environment renders rgb_array frames, is seen as pixels by the policy, and keeps
    # its final frame for the reward; ClipRewardVecEnv scores all due frames in one call.
    envs = make_clip_vec_env(
        args.env_id,
        args.n_envs,
        client,
        args.prompt,
        seed=0,
        wrapper_class=PixelObservation,
        n_eval=args.n_eval,
        env_weight=args.env_weight,
        clip_weight=args.clip_weight,
        templates=args.templates,
    )
    batches_before, images_before = vision_batches()
    model = PPO(
        "CnnPolicy", envs, n_steps=256, batch_size=256, learning_rate=2.5e-4, verbose=1, seed=0
    )
    model.learn(total_timesteps=args.timesteps)
    batches, images = vision_batches()
    if batches > batches_before:
        mean = (images - images_before) / (batches - batches_before)
        print(
            f"server vision batches during training: {batches - batches_before:.0f}, "
            f"mean size {mean:.2f} images ({args.n_envs} envs)"
        )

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
