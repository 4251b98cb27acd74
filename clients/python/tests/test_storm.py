"""Every answer a grpcio caller gets is readable, in a storm of cancellations and short deadlines.

grpcio (1.85) sometimes hands a caller whose deadline passes as the answer arrives a compressed
answer as if it were not compressed (INTERNAL "Exception deserializing response!"), so the
server never compresses its answers (docs/api.md#compression). The first test checks that on the
wire, whatever the caller accepts; the second is a few seconds of the storm `make storm` runs
for minutes (tools/grpc_storm.py): about one answer in 10,000 came back unreadable before.
"""

from __future__ import annotations

import importlib
import socket
import sys

import pytest

from helpers import REPO
from reward_client._proto import reward_pb2
from reward_client.testing import LocalServer

# tools/grpc_storm.py, the storm of `make storm` (tools/ is no package; its worker processes
# import it by name, so its folder goes on the path they inherit).
sys.path.insert(0, str(REPO / "tools"))
grpc_storm = importlib.import_module("grpc_storm")

PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
DATA, HEADERS, RST_STREAM, SETTINGS, GOAWAY = 0x0, 0x1, 0x3, 0x4, 0x7
END_STREAM, END_HEADERS, ACK = 0x1, 0x4, 0x1


def _frame(kind: int, flags: int, stream: int, payload: bytes = b"") -> bytes:
    return (
        len(payload).to_bytes(3, "big") + bytes([kind, flags]) + stream.to_bytes(4, "big") + payload
    )


def _literal(name: str, value: str) -> bytes:
    """An HPACK literal header field, not indexed, without Huffman coding (short strings)."""
    n, v = name.encode(), value.encode()
    assert len(n) < 127 and len(v) < 127
    return b"\x00" + bytes([len(n)]) + n + bytes([len(v)]) + v


def _read_exact(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("the server closed the connection")
        data += chunk
    return data


def raw_info_answer(address: str, accept_encoding: str) -> tuple[int, bytes]:
    """One Info call over a hand-made HTTP/2 connection, its request saying
    `grpc-accept-encoding: accept_encoding`; returns the answer's compressed flag and message."""
    host, port = address.rsplit(":", 1)
    block = b"".join(
        _literal(k, v)
        for k, v in [
            (":method", "POST"),
            (":scheme", "http"),
            (":path", grpc_storm.INFO),
            (":authority", address),
            ("content-type", "application/grpc"),
            ("te", "trailers"),
            ("grpc-accept-encoding", accept_encoding),
        ]
    )
    with socket.create_connection((host, int(port)), timeout=10) as sock:
        sock.sendall(
            PREFACE
            + _frame(SETTINGS, 0, 0)
            + _frame(HEADERS, END_HEADERS, 1, block)
            + _frame(DATA, END_STREAM, 1, b"\x00\x00\x00\x00\x00")  # an empty InfoRequest
        )
        body = b""
        while True:
            head = _read_exact(sock, 9)
            length, kind, flags = int.from_bytes(head[:3], "big"), head[3], head[4]
            stream = int.from_bytes(head[5:9], "big") & 0x7FFFFFFF
            payload = _read_exact(sock, length)
            if kind == SETTINGS and not flags & ACK:
                sock.sendall(_frame(SETTINGS, ACK, 0))
            elif kind in (RST_STREAM, GOAWAY):
                raise ConnectionError(f"the server sent frame type {kind}: {payload!r}")
            elif stream == 1 and kind == DATA:
                body += payload
            if stream == 1 and flags & END_STREAM:
                break
    assert len(body) >= 5, f"no answer message: {body!r}"
    size = int.from_bytes(body[1:5], "big")
    assert len(body) == 5 + size
    return body[0], body[5:]


@pytest.mark.parametrize("accept", ["identity, deflate, gzip", "gzip", "deflate", "identity"])
def test_answers_are_never_compressed_whatever_the_caller_accepts(
    server: LocalServer, accept: str
) -> None:
    # "identity, deflate, gzip" is what every grpcio channel sends by default.
    flag, message = raw_info_answer(server.address, accept)
    assert flag == 0, f"the answer is compressed (flag {flag}) for grpc-accept-encoding {accept!r}"
    assert reward_pb2.InfoResponse.FromString(message).embedding_dim == 32


def test_a_short_storm_of_cancellations_and_short_deadlines_gives_only_readable_answers(
    fresh_server: LocalServer,
) -> None:
    summary = grpc_storm.storm(fresh_server.address, callers=16, processes=2, seconds=5)
    outcomes = summary["outcomes"]
    assert summary["unreadable"] == 0, summary
    assert summary["internal"] == 0, summary
    # The storm really ran: answers delivered, calls cancelled, deadlines passed.
    assert outcomes.get("ok", 0) > 500, summary
    assert outcomes.get("CANCELLED", 0) > 100, summary
    assert outcomes.get("DEADLINE_EXCEEDED", 0) > 100, summary
    # Answers arrived in the race with a deadline, where grpcio misread compressed ones.
    assert summary["by_mode"].get("deadline_1_20ms:ok", 0) > 100, summary
