"""Python client of the reward server: CLIP similarities and rewards for robot RL, over gRPC.

    from reward_client import RewardClient
    with RewardClient("127.0.0.1:50051") as client:
        result = client.similarity(frames, "a pole standing upright")   # frames: uint8 (N, H, W, 3)
        result.similarities, result.rewards                             # float32 (N,)
        client.similarity(frames, texts=goals)                          # one goal per frame
        client.similarity(frames, prompt="red_W")                       # a learned prompt
        client.similarity(frames, goal_embedding=client.image_goal(pictures))  # an image goal
        client.info().heads[0].num_frames                               # ServerInfo, a dataclass

`reward_client.aio.AsyncRewardClient` is the asyncio twin, `reward_client.gym` has the gymnasium
reward wrappers, and every failure is a `RewardError` subclass carrying the gRPC code.
"""

from .channel import NO_RETRY, Retry
from .client import RewardClient
from .errors import (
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
from .messages import (
    Embeddings,
    HeadInfo,
    PromptInfo,
    ServerInfo,
    Similarities,
    TowerInfo,
    TrajectoryScores,
)

__version__ = "0.1.0"

__all__ = [
    "NO_RETRY",
    "Cancelled",
    "DeadlineExceeded",
    "Embeddings",
    "HeadInfo",
    "Internal",
    "InvalidArgument",
    "MessageTooLarge",
    "NotFound",
    "NotSupportedByServer",
    "PromptInfo",
    "ResourceExhausted",
    "Retry",
    "RewardClient",
    "RewardError",
    "ServerInfo",
    "Similarities",
    "TlsError",
    "TowerInfo",
    "TrajectoryScores",
    "Unauthenticated",
    "Unavailable",
    "Unimplemented",
]
