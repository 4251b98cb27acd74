"""A short, bounded, loopback-only load on a reward-server, through the Python client.

It exercises every series the dashboard and the alerts read: Similarity, Embed and Info calls,
repeated prompts (text-cache hits) and new ones (misses and text-tower runs), bad input
(invalid_argument), and bursts as large as a small queue (refused with resource_exhausted, and
counted as queue rejections, whenever other callers hold a slot), from several threads so that
batches form. Run the server with --queue-size 8, the burst's size: a larger request could never
fit and would be invalid_argument.

Every call names a tenant in the x-reward-tenant header, so the per-tenant series exist for two
tenants: the Similarity callers alternate between "sweep" and "eval", and the mixed caller, whose
bursts are refused, is "sweep".
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable

import numpy as np
from reward_client import InvalidArgument, ResourceExhausted, Retry, RewardClient

PROMPTS = ("a pole standing upright", "a cart on a track", "a green snake", "a robot arm")
TENANTS = ("sweep", "eval")
"""The load's tenants: Similarity caller i is TENANTS[i % 2]; the mixed caller is TENANTS[0]."""


def tenant_client(address: str, tenant: str) -> RewardClient:
    """A client whose every call names `tenant` in the x-reward-tenant header, and which raises
    every refusal at once (no RetryInfo retries), so the load's counts are the server's."""
    return RewardClient(address, timeout=30, tenant=tenant, retry=Retry(retry_info=False))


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

    def count(outcome: str, tenant: str) -> None:
        """Counts `outcome` ("<call> <status>") and, per tenant, "tenant <tenant> <status>"."""
        with lock:
            outcomes[outcome] += 1
            outcomes[f"tenant {tenant} {outcome.rsplit(' ', 1)[1]}"] += 1

    def similarity_caller(index: int) -> None:
        rng = np.random.default_rng(seed + index)
        tenant = TENANTS[index % len(TENANTS)]
        with tenant_client(address, tenant) as client:
            while time.monotonic() < deadline:
                if not active(index):
                    time.sleep(0.05)
                    continue
                try:
                    client.similarity(
                        _frames(rng, int(rng.integers(1, 3))),
                        PROMPTS[int(rng.integers(len(PROMPTS)))],
                    )
                    count("similarity ok", tenant)
                except ResourceExhausted:
                    count("similarity resource_exhausted", tenant)

    def mixed_caller() -> None:
        rng = np.random.default_rng(seed + 1000)
        tenant = TENANTS[0]
        with tenant_client(address, tenant) as client:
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
                        count(f"{name} ok", tenant)
                    except InvalidArgument:
                        count(f"{name} invalid_argument", tenant)
                    except ResourceExhausted:
                        count(f"{name} resource_exhausted", tenant)
                time.sleep(0.1)

    threads = [threading.Thread(target=similarity_caller, args=(i,)) for i in range(max_callers)]
    threads.append(threading.Thread(target=mixed_caller))
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return outcomes
