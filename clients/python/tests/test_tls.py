"""TLS, mutual TLS and target forms against the real server, with certificates made in the test.

The server is started with --tls-cert/--tls-key (and --tls-client-ca for mutual TLS); the clients
connect by https:// targets or tls=True. Misconfigurations (a wrong CA, no client certificate, TLS
to a plaintext server and the reverse) must fail at once with a message that says what to change.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from helpers import frames, start_server
from reward_client import Retry, RewardClient, Target, TlsError, Unauthenticated, Unavailable
from reward_client._channel import Endpoint, parse_target
from reward_client.aio import AsyncRewardClient
from reward_client.testing import LocalServer, free_port
from tls import Authority

API_KEY = "tls-test-key"
# Many slow attempts: a test whose call were retried would take tens of seconds.
PATIENT = Retry(attempts=20, initial_backoff=1.0, max_backoff=1.0, jitter=0.0)


@dataclass(frozen=True)
class Pki:
    """The files of one test CA: its certificate, a client pair it signed, and an outsider's."""

    ca: Path
    client_cert: Path
    client_key: Path
    other_ca: Path
    other_cert: Path
    other_key: Path
    server_cert: Path
    server_key: Path


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    """A CA with server and client certificates, and a second CA that signed nothing of ours."""
    out = tmp_path_factory.mktemp("pki")
    ca, other = Authority.create("reward test CA"), Authority.create("another CA")
    server_cert, server_key = ca.issue_server(out)
    client_cert, client_key = ca.issue_client(out)
    other_cert, other_key = other.issue_client(out, "outsider")
    return Pki(
        ca=ca.write(out / "ca.pem"),
        client_cert=client_cert,
        client_key=client_key,
        other_ca=other.write(out / "other-ca.pem"),
        other_cert=other_cert,
        other_key=other_key,
        server_cert=server_cert,
        server_key=server_key,
    )


@pytest.fixture(scope="module")
def tls_server(pki: Pki, tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalServer]:
    """A TLS server (no client certificates asked) that wants an API key."""
    keys = tmp_path_factory.mktemp("keys") / "keys"
    keys.write_text(f"{API_KEY}\n")
    s = start_server(
        "--tls-cert", str(pki.server_cert), "--tls-key", str(pki.server_key),
        "--api-key-file", str(keys),
    )  # fmt: skip
    yield s
    s.stop()


@pytest.fixture(scope="module")
def mtls_server(pki: Pki) -> Iterator[LocalServer]:
    """A mutual-TLS server: client certificates signed by the test CA are required."""
    s = start_server(
        "--tls-cert", str(pki.server_cert), "--tls-key", str(pki.server_key),
        "--tls-client-ca", str(pki.ca),
    )  # fmt: skip
    yield s
    s.stop()


def port(server: LocalServer) -> str:
    """The server's port."""
    return server.address.rsplit(":", 1)[1]


def test_https_target_verifies_the_server_with_the_given_ca(
    tls_server: LocalServer, pki: Pki
) -> None:
    batch = frames(2, seed=21)
    with RewardClient(
        f"https://localhost:{port(tls_server)}", root_certificates=pki.ca, api_key=API_KEY
    ) as by_url:
        assert by_url.tls
        assert by_url.info().embedding_dim == 32
        expected = by_url.similarity(batch, "a red snake").similarities
    # tls=True on a host:port target, the CA as PEM bytes, an IP address the certificate lists.
    with RewardClient(
        f"127.0.0.1:{port(tls_server)}",
        tls=True,
        root_certificates=pki.ca.read_bytes(),
        api_key=API_KEY,
    ) as by_flag:
        got = by_flag.similarity(batch, "a red snake").similarities
    np.testing.assert_allclose(got, expected, atol=1e-5)


def test_tls_still_needs_the_api_key(tls_server: LocalServer, pki: Pki) -> None:
    target = f"https://localhost:{port(tls_server)}"
    with RewardClient(target, root_certificates=pki.ca) as anonymous:
        with pytest.raises(Unauthenticated):
            anonymous.info()
    with RewardClient(target, root_certificates=pki.ca, api_key="wrong") as wrong:
        with pytest.raises(Unauthenticated):
            wrong.similarity(frames(1), "x")


def test_a_list_of_https_targets_is_verified_by_host_name(
    tls_server: LocalServer, pki: Pki
) -> None:
    # Resolved to one ipv4: list; the certificate is checked against the first item's name.
    target = f"https://localhost:{port(tls_server)}"
    with RewardClient([target, target], root_certificates=pki.ca, api_key=API_KEY) as c:
        for _ in range(3):
            assert c.info().embedding_dim == 32


def test_a_wrong_ca_fails_at_once_and_says_so(tls_server: LocalServer, pki: Pki) -> None:
    started = time.monotonic()
    with RewardClient(
        f"https://localhost:{port(tls_server)}", root_certificates=pki.other_ca, retry=PATIENT
    ) as c:
        with pytest.raises(TlsError) as caught:
            c.info()
    assert time.monotonic() - started < 5, "a handshake failure is not retried"
    assert isinstance(caught.value, Unavailable)
    assert "root_certificates" in caught.value.message
    assert "unable to get local issuer certificate" in caught.value.message
    # Without root_certificates gRPC's public roots are used, which know no test CA either.
    with RewardClient(f"https://localhost:{port(tls_server)}", retry=PATIENT) as public:
        with pytest.raises(TlsError, match="root_certificates"):
            public.info()


def test_plaintext_to_a_tls_server_says_to_use_tls(tls_server: LocalServer) -> None:
    retry = Retry(attempts=2, initial_backoff=0.1, jitter=0.0)
    with RewardClient(tls_server.address, retry=retry) as c:
        with pytest.raises(Unavailable) as caught:
            c.info()
    assert "tls=True" in caught.value.message and "https://" in caught.value.message


def test_tls_to_a_plaintext_server_fails_at_once(server: LocalServer, pki: Pki) -> None:
    started = time.monotonic()
    with RewardClient(server.address, tls=True, root_certificates=pki.ca, retry=PATIENT) as c:
        with pytest.raises(TlsError, match="does not speak TLS"):
            c.info()
    assert time.monotonic() - started < 5


def test_mutual_tls_needs_a_client_certificate_from_the_servers_ca(
    mtls_server: LocalServer, pki: Pki
) -> None:
    target = f"https://localhost:{port(mtls_server)}"
    started = time.monotonic()
    with RewardClient(target, root_certificates=pki.ca, retry=PATIENT) as without:
        with pytest.raises(TlsError) as caught:
            without.info()
    assert "client_certificate" in caught.value.message and "mutual TLS" in caught.value.message
    with RewardClient(
        target,
        root_certificates=pki.ca,
        client_certificate=pki.other_cert,
        client_key=pki.other_key,
        retry=PATIENT,
    ) as outsider:
        with pytest.raises(TlsError, match="refused this client certificate"):
            outsider.info()
    assert time.monotonic() - started < 10, "neither refusal is retried"
    with RewardClient(
        target,
        root_certificates=pki.ca,
        client_certificate=pki.client_cert,
        client_key=pki.client_key.read_text(),
    ) as member:
        assert member.info().embedding_dim == 32
        assert member.similarity(frames(1), "a pole").similarities.shape == (1,)


def test_the_asyncio_client_speaks_tls_and_mutual_tls(mtls_server: LocalServer, pki: Pki) -> None:
    target = f"https://localhost:{port(mtls_server)}"

    async def calls() -> None:
        async with AsyncRewardClient(
            target,
            root_certificates=pki.ca,
            client_certificate=pki.client_cert,
            client_key=pki.client_key,
        ) as member:
            assert (await member.info()).embedding_dim == 32
        async with AsyncRewardClient(target, root_certificates=pki.ca, retry=PATIENT) as without:
            with pytest.raises(TlsError, match="client_certificate"):
                await without.info()

    started = time.monotonic()
    asyncio.run(calls())
    assert time.monotonic() - started < 10


def test_http_targets_are_plaintext(fresh_server: LocalServer) -> None:
    # Before, gRPC took "http://..." for a host name: five retries, then "Misformatted domain name".
    with RewardClient(f"http://{fresh_server.address}", retry=Retry(attempts=5)) as c:
        assert not c.tls
        assert c.info().embedding_dim == 32
    assert fresh_server.metric("reward_requests_total", rpc="Info", status="ok") == 1
    with RewardClient(f"http://localhost:{port(fresh_server)}/") as by_name:
        assert by_name.info().embedding_dim == 32


@pytest.mark.parametrize(
    ("target", "expected"),
    [
        ("https://reward.example:50051", Endpoint("reward.example:50051", tls=True)),
        ("HTTPS://reward.example:50051/", Endpoint("reward.example:50051", tls=True)),
        ("http://127.0.0.1:50051", Endpoint("127.0.0.1:50051", tls=False)),
        ("https://[::1]:50051", Endpoint("[::1]:50051", tls=True)),
        ("https://reward.example", Endpoint("reward.example:443", tls=True)),
        ("http://reward.example", Endpoint("reward.example:80", tls=False)),
        ("127.0.0.1:50051", Endpoint("127.0.0.1:50051")),
        ("dns:///reward.example:50051", Endpoint("dns:///reward.example:50051")),
        (
            ["https://127.0.0.1:1", "https://127.0.0.2:2"],
            Endpoint("ipv4:127.0.0.1:1,127.0.0.2:2", "127.0.0.1:1", tls=True),
        ),
        (
            "http://127.0.0.1:1, 127.0.0.2:2",
            Endpoint("ipv4:127.0.0.1:1,127.0.0.2:2", "127.0.0.1:1", tls=False),
        ),
    ],
)
def test_target_forms(target: Target, expected: Endpoint) -> None:
    assert parse_target(target) == expected


@pytest.mark.parametrize(
    ("target", "message"),
    [
        ("grpc://127.0.0.1:1", "unknown scheme grpc://"),
        ("http://127.0.0.1:1/reward", "no path"),
        ("https://127.0.0.1:99999", "port '99999'"),
        ("https://::1:50051", "brackets"),
        ("https://:50051", "no host"),
        (["https://127.0.0.1:1", "http://127.0.0.2:2"], "mix http:// and https://"),
        (["dns:///a:1", "127.0.0.1:2"], "cannot be one item of a list"),
    ],
)
def test_bad_targets_are_refused_with_the_reason(target: Target, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        RewardClient(target)


def test_contradictions_and_bad_certificate_files_are_value_errors(
    pki: Pki, tmp_path: Path
) -> None:
    def refused(message: str, target: str = "127.0.0.1:1", **kwargs: Any) -> None:
        with pytest.raises(ValueError, match=message):
            RewardClient(target, **kwargs)
        with pytest.raises(ValueError, match=message):
            AsyncRewardClient(target, **kwargs)

    refused(r"http:// \(plaintext\) but tls=True", "http://127.0.0.1:1", tls=True)
    refused("root_certificates need TLS", "http://127.0.0.1:1", root_certificates=pki.ca)
    refused(r"https:// \(TLS\) but tls=False", "https://127.0.0.1:1", tls=False)
    refused("tls=False but root_certificates", tls=False, root_certificates=pki.ca)
    refused("client_key is missing", tls=True, client_certificate=pki.client_cert)
    refused("client_certificate is missing", tls=True, client_key=pki.client_key)
    refused("root_certificates: cannot read", tls=True, root_certificates=tmp_path / "absent.pem")
    not_pem = tmp_path / "ca.der"
    not_pem.write_bytes(b"\x30\x82\x01\x0a")
    refused("root_certificates: .* is not PEM", tls=True, root_certificates=not_pem)
    # Key and certificate swapped: each file holds the other kind.
    refused(
        "client_certificate: .* holds PRIVATE KEY, not a CERTIFICATE",
        tls=True,
        client_certificate=pki.client_key,
        client_key=pki.client_cert,
    )


def test_certificates_alone_imply_tls(pki: Pki) -> None:
    with RewardClient("127.0.0.1:1", root_certificates=pki.ca) as c:
        assert c.tls
    with RewardClient("127.0.0.1:1") as plain:
        assert not plain.tls


def test_wait_ready_raises_the_tls_failure_instead_of_waiting(
    tls_server: LocalServer, pki: Pki
) -> None:
    target = f"https://localhost:{port(tls_server)}"
    with RewardClient(target, root_certificates=pki.ca) as good:
        good.wait_ready(10)
    started = time.monotonic()
    with RewardClient(target, root_certificates=pki.other_ca) as wrong:
        with pytest.raises(TlsError, match="root_certificates"):
            wrong.wait_ready(30)

    async def wait() -> None:
        async with AsyncRewardClient(target, root_certificates=pki.ca) as good:
            await good.wait_ready(10)
        async with AsyncRewardClient(target, root_certificates=pki.other_ca) as wrong:
            with pytest.raises(TlsError, match="root_certificates"):
                await wrong.wait_ready(30)

    asyncio.run(wait())
    assert time.monotonic() - started < 10, "not the 30 s timeout"


def test_wait_ready_on_tls_still_waits_for_a_server_that_is_not_up(pki: Pki) -> None:
    started = time.monotonic()
    with RewardClient(f"https://localhost:{free_port()}", root_certificates=pki.ca) as c:
        with pytest.raises(Unavailable, match=r"within 1\.5 s") as caught:
            c.wait_ready(1.5)
    assert not isinstance(caught.value, TlsError)
    assert 1.4 < time.monotonic() - started < 8
