"""A short, bounded, loopback-only load on a reward-server, through the Python client.

It exercises every series the dashboard and the alerts read: Similarity, Embed and Info calls,
repeated prompts (text-cache hits) and new ones (misses and text-tower runs), bad input
(invalid_argument), and bursts as large as a small queue (refused with resource_exhausted, and
counted as queue rejections, whenever other callers hold a slot), from several threads so that
batches form. Run the server with --queue-size 8, the burst's size: a larger request could never
fit and would be invalid_argument.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable

import numpy as np
from reward_client import InvalidArgument, ResourceExhausted, RewardClient

PROMPTS = ("a pole standing upright", "a cart on a track", "a green snake", "a robot arm")


def _frames(rng: np.random.Generator, n: int, side: int = 64) -> np.ndarray:
    return rng.integers(0, 256, (n, side, side, 3), dtype=np.uint8)


def run_load(
    address: str,
    seconds: float,
    callers: int | Callable[[float], int] = 3,
    seed: int = 0,
) -> Counter[str]:
    """Sends load for `seconds`; `callers` is a count or a function of the elapsed fraction
    (0 to 1) giving how many Similarity callers are active. Returns outcome counts."""
    outcomes: Counter[str] = Counter()
    lock = threading.Lock()
    started = time.monotonic()
    deadline = started + seconds
    max_callers = callers if isinstance(callers, int) else max(callers(i / 20) for i in range(21))

    def active(index: int) -> bool:
        if isinstance(callers, int):
            return True
        return index < callers(min((time.monotonic() - started) / seconds, 1.0))

    def count(outcome: str) -> None:
        with lock:
            outcomes[outcome] += 1

    def similarity_caller(index: int) -> None:
        rng = np.random.default_rng(seed + index)
        with RewardClient(address, timeout=30) as client:
            while time.monotonic() < deadline:
                if not active(index):
                    time.sleep(0.05)
                    continue
                try:
                    client.similarity(
                        _frames(rng, int(rng.integers(1, 3))),
                        PROMPTS[int(rng.integers(len(PROMPTS)))],
                    )
                    count("similarity ok")
                except ResourceExhausted:
                    count("similarity resource_exhausted")

    def mixed_caller() -> None:
        rng = np.random.default_rng(seed + 1000)
        with RewardClient(address, timeout=30) as client:
            i = 0
            while time.monotonic() < deadline:
                i += 1
                new_text, prompt = f"new instruction {seed}-{i}", PROMPTS[i % len(PROMPTS)]
                calls: list[tuple[str, Callable[..., object], tuple, dict]] = [
                    ("embed", client.embed, (_frames(rng, 2), [new_text, PROMPTS[0]]), {}),
                    ("info", client.info, (), {}),
                    ("photo", client.similarity, (_frames(rng, 1), prompt), {"templates": "photo"}),
                    ("bad input", client.similarity, (_frames(rng, 1), ""), {}),
                    ("burst", client.similarity, (_frames(rng, 8, 16), PROMPTS[1]), {}),
                ]
                for name, call, args, kwargs in calls:
                    try:
                        call(*args, **kwargs)
                        count(f"{name} ok")
                    except InvalidArgument:
                        count(f"{name} invalid_argument")
                    except ResourceExhausted:
                        count(f"{name} resource_exhausted")
                time.sleep(0.1)

    threads = [threading.Thread(target=similarity_caller, args=(i,)) for i in range(max_callers)]
    threads.append(threading.Thread(target=mixed_caller))
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return outcomes
