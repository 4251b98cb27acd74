#!/usr/bin/env python3
"""A storm of grpcio calls with cancellations and 1 ms deadlines; every answer's bytes checked.

Callers (threads in several processes, each process with its own grpcio channel) call `Info`
in a loop, each call one of: a plain call, a call with a 1 ms deadline, one with a deadline
between 1 and 20 ms (near the answer's latency, where the race with the deadline is), or a call
cancelled 0-3 ms after it starts. Answers are asked for as raw bytes and compared with the
answer of a calm call, so an answer the client could not read is caught and classified:
`compressed_raw` is a compressed message handed over as if it were not (what grpcio reports as
INTERNAL "Exception deserializing response!"), `garbled` anything else that differs.

    python tools/grpc_storm.py --seconds 30   # starts target/release/reward-server
    python tools/grpc_storm.py --target 127.0.0.1:50051 --seconds 30

It prints one JSON summary and exits 1 if any answer was unreadable or any call ended with a
code other than OK, DEADLINE_EXCEEDED, CANCELLED or UNAVAILABLE (or, with --min-calls, if fewer
calls ran; with --max-unavailable, if more ended UNAVAILABLE). UNAVAILABLE is counted, not
failed, by default: under this storm the server's HTTP/2 layer (h2's defence against rapid
resets) closes a connection now and then with GOAWAY ENHANCE_YOUR_CALM "too_many_resets", and
the calls in flight on it end UNAVAILABLE (docs/api.md#compression).
Run from the repository root with the project's virtualenv (`make python-venv`); `make storm`
runs the long version.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import random
import sys
import threading
import time
import zlib
from collections import Counter
from pathlib import Path
from typing import Any

import grpc

from reward_client._proto import reward_pb2
from reward_client.testing import LocalServer, repo_root

INFO = "/reward.v1.RewardService/Info"
MODES = ("plain", "deadline_1ms", "deadline_1_20ms", "cancel")
EXPECTED = ("ok", "DEADLINE_EXCEEDED", "CANCELLED")
"""The outcomes a storm may end calls with."""


def _classify(raw: bytes, expected: bytes) -> str:
    if raw == expected:
        return "ok"
    for wbits in (zlib.MAX_WBITS, 16 + zlib.MAX_WBITS):  # deflate (zlib) and gzip
        try:
            if zlib.decompress(raw, wbits) == expected:
                return "compressed_raw"
        except zlib.error:
            pass
    return "garbled"


def _one_call(stub: Any, mode: str, expected: bytes, rng: random.Random) -> tuple[str, float]:
    request = reward_pb2.InfoRequest().SerializeToString()
    started = time.perf_counter()
    try:
        if mode == "plain":
            raw = stub(request, timeout=30)
        elif mode == "deadline_1ms":
            raw = stub(request, timeout=0.001)
        elif mode == "deadline_1_20ms":
            raw = stub(request, timeout=rng.uniform(0.001, 0.02))
        else:
            future = stub.future(request, timeout=30)
            time.sleep(rng.uniform(0, 0.003))
            future.cancel()
            raw = future.result()
    except grpc.FutureCancelledError:
        return "CANCELLED", time.perf_counter() - started
    except grpc.RpcError as e:
        code = e.code() if hasattr(e, "code") else None
        name = code.name if code is not None else "UNKNOWN"
        if name == "INTERNAL":
            name = f"INTERNAL: {e.details() if hasattr(e, 'details') else ''}"
        return name, time.perf_counter() - started
    return _classify(raw, expected), time.perf_counter() - started


def _worker(
    target: str,
    threads: int,
    seconds: float,
    expected: bytes,
    seed: int,
    modes: tuple[str, ...],
    out: Any,
) -> None:
    channel = grpc.insecure_channel(target)
    stub: Any = channel.unary_unary(INFO)  # no deserializer: raw bytes
    grpc.channel_ready_future(channel).result(timeout=30)
    end = time.monotonic() + seconds
    lock = threading.Lock()
    outcomes: Counter[str] = Counter()
    by_mode: Counter[str] = Counter()
    plain_latencies: list[float] = []
    samples: list[str] = []

    def caller(index: int) -> None:
        rng = random.Random(seed * 1000 + index)
        local: Counter[str] = Counter()
        local_modes: Counter[str] = Counter()
        latencies: list[float] = []
        bad: list[str] = []
        while time.monotonic() < end:
            mode = rng.choice(modes)
            outcome, elapsed = _one_call(stub, mode, expected, rng)
            local[outcome] += 1
            local_modes[f"{mode}:{outcome}"] += 1
            if mode == "plain" and outcome == "ok":
                latencies.append(elapsed)
            if outcome in ("compressed_raw", "garbled") and len(bad) < 3:
                bad.append(f"{mode}:{outcome}")
        with lock:
            outcomes.update(local)
            by_mode.update(local_modes)
            plain_latencies.extend(latencies)
            samples.extend(bad)

    pool = [threading.Thread(target=caller, args=(i,)) for i in range(threads)]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    channel.close()
    out.put(
        {
            "outcomes": dict(outcomes),
            "by_mode": dict(by_mode),
            "latencies": plain_latencies,
            "samples": samples,
        }
    )


def storm(
    target: str,
    callers: int = 64,
    processes: int = 4,
    seconds: float = 30,
    modes: tuple[str, ...] = MODES,
) -> dict[str, Any]:
    """Runs the storm against `target`; returns the summary (see the module docstring).

    Each call is one of `modes` (a subset of MODES), picked at random."""
    unknown = set(modes) - set(MODES)
    if unknown or not modes:
        raise ValueError(f"modes {sorted(unknown)} are not among {MODES}")
    with grpc.insecure_channel(target) as channel:
        grpc.channel_ready_future(channel).result(timeout=30)
        info: Any = channel.unary_unary(INFO)
        expected: bytes = info(reward_pb2.InfoRequest().SerializeToString(), timeout=30)
    reward_pb2.InfoResponse.FromString(expected)  # the calm answer reads
    processes = max(1, min(processes, callers))
    per = [callers // processes + (1 if i < callers % processes else 0) for i in range(processes)]
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    started = time.monotonic()
    workers = [
        ctx.Process(target=_worker, args=(target, n, seconds, expected, i, tuple(modes), queue))
        for i, n in enumerate(per)
    ]
    for w in workers:
        w.start()
    results = [queue.get(timeout=seconds + 120) for _ in workers]
    for w in workers:
        w.join()
    wall = time.monotonic() - started
    outcomes: Counter[str] = Counter()
    by_mode: Counter[str] = Counter()
    latencies: list[float] = []
    samples: list[str] = []
    for r in results:
        outcomes.update(r["outcomes"])
        by_mode.update(r["by_mode"])
        latencies.extend(r["latencies"])
        samples.extend(r["samples"])
    latencies.sort()

    def pct(q: float) -> float | None:
        if not latencies:
            return None
        return round(1000 * latencies[min(len(latencies) - 1, int(q * len(latencies)))], 2)

    calls = sum(outcomes.values())
    unreadable = outcomes["compressed_raw"] + outcomes["garbled"]
    internal = sum(n for k, n in outcomes.items() if k.startswith("INTERNAL"))
    unexpected = sum(
        n
        for k, n in outcomes.items()
        if k not in EXPECTED and k not in ("compressed_raw", "garbled", "UNAVAILABLE")
    )
    return {
        "target": target,
        "callers": callers,
        "processes": processes,
        "seconds": round(wall, 1),
        "calls": calls,
        "calls_per_second": round(calls / wall, 1),
        "answer_bytes": len(expected),
        "unreadable": unreadable,
        "internal": internal,
        "unavailable": outcomes["UNAVAILABLE"],
        "unexpected_codes": unexpected,
        "outcomes": dict(sorted(outcomes.items())),
        "by_mode": dict(sorted(by_mode.items())),
        "plain_ok_ms": {"p50": pct(0.5), "p99": pct(0.99), "max": pct(1.0)},
        "bad_samples": samples[:10],
    }


def main() -> int:
    root = repo_root(__file__)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--target", help="a running server (host:port); default: start --server")
    p.add_argument("--server", default=str(root / "target" / "release" / "reward-server"))
    p.add_argument("--model", default="models/snake-clip")
    p.add_argument("--server-arg", action="append", default=[], help="extra server flag")
    p.add_argument("--callers", type=int, default=64)
    p.add_argument("--processes", type=int, default=4)
    p.add_argument("--seconds", type=float, default=30)
    p.add_argument(
        "--modes", default=",".join(MODES), help=f"comma-separated subset of {','.join(MODES)}"
    )
    p.add_argument("--min-calls", type=int, default=0, help="fail if fewer calls ran")
    p.add_argument(
        "--max-unavailable",
        type=int,
        default=-1,
        help="fail if more calls than this end UNAVAILABLE (default: report only)",
    )
    p.add_argument("--json", type=Path, help="also write the summary here")
    args = p.parse_args()

    server = None
    target = args.target
    if target is None:
        server = LocalServer(args.server, args.model, args=args.server_arg, cwd=root).start()
        target = server.address
    try:
        modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
        summary = storm(target, args.callers, args.processes, args.seconds, modes)
    finally:
        if server is not None:
            server.stop()
    text = json.dumps(summary, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    failed = summary["unreadable"] or summary["internal"] or summary["unexpected_codes"]
    if 0 <= args.max_unavailable < summary["unavailable"]:
        print(f"{summary['unavailable']} calls UNAVAILABLE, more than --max-unavailable")
        failed = True
    if summary["calls"] < args.min_calls:
        print(f"only {summary['calls']} calls, fewer than --min-calls {args.min_calls}")
        failed = True
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
