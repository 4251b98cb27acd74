"""Python client of the reward server: CLIP similarities and rewards for robot RL, over gRPC.

    from reward_client import RewardClient
    with RewardClient("127.0.0.1:50051", tenant="team-a") as client:
        result = client.similarity(frames, "a pole standing upright")   # frames: uint8 (N, H, W, 3)
        result.similarities, result.rewards                             # float32 (N,)
        client.similarity(frames, texts=goals)                          # one goal per frame
        client.similarity(frames, prompt="red_W")                       # a learned prompt
        client.similarity(frames, goal_embedding=client.image_goal(pictures))  # an image goal
        client.info().heads[0].num_frames                               # ServerInfo, a dataclass

`AsyncRewardClient` is the asyncio twin (also `reward_client.aio.AsyncRewardClient`),
`reward_client.gym` has the gymnasium reward wrappers, `reward_client.sb3` the Stable-Baselines3
one, and `reward_client.testing` runs a real server for tests. Every failure is a `RewardError`
subclass carrying the gRPC code and what the server's google.rpc details say: `reason`,
`metadata`, `retry_delay` and `field_violations`.

Everything this module exports (`__all__`) is the public API; the underscored modules are not.
"""

from ._channel import NO_RETRY, Pem, Retry, Target
from ._client import RewardClient
from ._core import Compression
from ._details import ErrorDetails
from ._errors import (
    Cancelled,
    DeadlineExceeded,
    Internal,
    InvalidArgument,
    MessageTooLarge,
    NotFound,
    NotSupportedByServer,
    ResourceExhausted,
    RewardError,
    TlsError,
    Unauthenticated,
    Unavailable,
    Unimplemented,
)
from ._frames import Frame, Frames
from ._messages import (
    Embeddings,
    GoalVector,
    HeadInfo,
    PromptInfo,
    ServerInfo,
    Similarities,
    Templates,
    TowerInfo,
    Trajectory,
    TrajectoryScores,
)
from .aio import AsyncRewardClient

__version__ = "0.1.0"
"""The package's version, the only place it is written (pyproject.toml reads it from here)."""

__all__ = [
    "NO_RETRY",
    "AsyncRewardClient",
    "Cancelled",
    "Compression",
    "DeadlineExceeded",
    "Embeddings",
    "ErrorDetails",
    "Frame",
    "Frames",
    "GoalVector",
    "HeadInfo",
    "Internal",
    "InvalidArgument",
    "MessageTooLarge",
    "NotFound",
    "NotSupportedByServer",
    "Pem",
    "PromptInfo",
    "ResourceExhausted",
    "Retry",
    "RewardClient",
    "RewardError",
    "ServerInfo",
    "Similarities",
    "Target",
    "Templates",
    "TlsError",
    "TowerInfo",
    "Trajectory",
    "TrajectoryScores",
    "Unauthenticated",
    "Unavailable",
    "Unimplemented",
]
