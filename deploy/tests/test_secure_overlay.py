"""The secure overlay (deploy/k8s-secure): TLS and API keys on, probes over TLS.

The overlay is the base plus deploy/components/secure, whose patches (a JSON patch appending to
the env, a strategic-merge patch for the rest) kustomize applies; the tests render it with
stack.kustomize_build (compared with `kubectl kustomize` where installed), validate the result
strictly, check it against the server's flags, and run its probe command for real against a
server started with the overlay's settings.
"""

from __future__ import annotations

import copy
import re
import shutil
import subprocess
from pathlib import Path

import kubernetes_validate
import pytest
import yaml
from reward_client.testing import LocalServer
from stack import (
    MODEL,
    REPO,
    by_kind,
    container,
    kubectl_kustomize,
    kustomize_build,
    rendered_deployment,
)
from stack import container_env as env
from test_manifests import VERSIONS

BASE = REPO / "deploy" / "k8s"
SECURE = REPO / "deploy" / "k8s-secure"
SECURE_COMPONENT = REPO / "deploy" / "components" / "secure"
MOUNT_ROOT = "/etc/reward-server"


def kustomization() -> dict:
    """The overlay's kustomization.yaml."""
    return yaml.safe_load((SECURE / "kustomization.yaml").read_text())


def base_deployment() -> dict:
    """The base Deployment."""
    return yaml.safe_load((BASE / "deployment.yaml").read_text())


def component() -> dict:
    """The secure component's kustomization.yaml."""
    return yaml.safe_load((SECURE_COMPONENT / "kustomization.yaml").read_text())


def secure_deployment() -> dict:
    """The overlay's Deployment as kustomize renders it."""
    return rendered_deployment(kustomize_build(SECURE))


def test_the_overlay_is_the_base_plus_the_component() -> None:
    k = kustomization()
    assert k["resources"] == ["../k8s"]
    assert k["components"] == ["../components/secure"]
    assert "patches" not in k, "the component owns the overlay's changes"
    c = component()
    assert (c["apiVersion"], c["kind"]) == ("kustomize.config.k8s.io/v1alpha1", "Component")
    base = base_deployment()
    for patch in c["patches"]:
        assert patch["target"] == {"kind": "Deployment", "name": base["metadata"]["name"]}
    # The base's image, tag included: TLS does not change what runs.
    assert "images" not in c
    base_image = container(rendered_deployment(kustomize_build(BASE)))["image"]
    assert container(secure_deployment())["image"] == base_image


@pytest.mark.parametrize("version", VERSIONS)
def test_the_patched_deployment_validates_strictly(version: str) -> None:
    kubernetes_validate.validate(secure_deployment(), version, strict=True)


def test_kustomize_renders_what_the_tests_check() -> None:
    rendered = kubectl_kustomize(SECURE)
    if rendered is None:
        pytest.skip("kubectl is not installed (stack.kustomize_build still renders the overlay)")
    assert by_kind(rendered) == by_kind(kustomize_build(SECURE))


def test_secrets_are_mounted_as_directories_and_the_flags_point_into_them(binary: Path) -> None:
    deployment = secure_deployment()
    pod = deployment["spec"]["template"]["spec"]
    volumes = {v["name"]: v for v in pod["volumes"]}
    mounts = container(deployment)["volumeMounts"]
    assert {m["name"] for m in mounts} == set(volumes)
    for mount in mounts:
        # subPath mounts never see a rotated Secret.
        assert "subPath" not in mount and mount["readOnly"] is True
        assert "secret" in volumes[mount["name"]]
    # Readable by the image's user through its group, by nobody else.
    assert pod["securityContext"]["fsGroup"] == pod["securityContext"]["runAsGroup"]
    assert all(v["secret"]["defaultMode"] == 0o440 for v in volumes.values())
    values = env(deployment)
    dirs = [m["mountPath"] for m in mounts]
    for name in ("REWARD_TLS_CERT", "REWARD_TLS_KEY", "REWARD_API_KEY_FILE"):
        assert any(str(values[name]).startswith(d + "/") for d in dirs), name
    help_text = subprocess.run([binary, "--help"], capture_output=True, text=True, check=True).stdout
    assert set(values) <= set(re.findall(r"\[env: (\w+)=", help_text))


def probes(deployment: dict) -> dict[str, list[str]]:
    """The exec command of each probe."""
    c = container(deployment)
    return {p: c[p]["exec"]["command"] for p in ("startupProbe", "readinessProbe", "livenessProbe")}


def test_probes_run_the_health_subcommand_within_their_timeouts() -> None:
    deployment = secure_deployment()
    c = container(deployment)
    listen_port = str(env(deployment)["REWARD_LISTEN"]).rsplit(":", 1)[1]
    for name, command in probes(deployment).items():
        assert command[:2] == ["reward-server", "health"], name
        assert command[command.index("--server") + 1] == f"127.0.0.1:{listen_port}", name
        assert command[command.index("--tls-ca") + 1].startswith(MOUNT_ROOT + "/tls/"), name
        timeout = float(command[command.index("--timeout") + 1].rstrip("s"))
        assert timeout < c[name]["timeoutSeconds"], f"{name}: kubelet would kill it first"


def openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def make_certificates(tls: Path, name: str) -> None:
    """A CA and a server certificate for `name` signed by it, as cert-manager would write them."""
    tls.mkdir(parents=True)
    openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
            "-keyout", str(tls / "ca.key"), "-out", str(tls / "ca.crt"), "-days", "1",
            "-subj", "/CN=test CA")
    openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
            "-keyout", str(tls / "tls.key"), "-out", str(tls / "tls.csr"), "-subj", f"/CN={name}")
    ext = tls / "ext.cnf"
    ext.write_text(f"subjectAltName=DNS:{name}\nextendedKeyUsage=serverAuth\n")
    openssl("x509", "-req", "-in", str(tls / "tls.csr"), "-CA", str(tls / "ca.crt"),
            "-CAkey", str(tls / "ca.key"), "-CAcreateserial", "-out", str(tls / "tls.crt"),
            "-days", "1", "-extfile", str(ext))


def write_secrets(deployment: dict, root: Path) -> None:
    """The two Secrets' files as the pod would have them, under `root` instead of /etc/reward-server:
    a certificate for the name the probes check, and one API key."""
    command = probes(deployment)["readinessProbe"]
    make_certificates(root / "tls", command[command.index("--tls-server-name") + 1])
    (root / "api-keys").mkdir()
    (root / "api-keys" / "keys").write_text("# training fleet\nk-1234567890\n")


def run_probe(binary: Path, cmd: list[str], root: Path, port: str) -> subprocess.CompletedProcess[str]:
    """One probe command of the Deployment, with its mounts under `root`, against 127.0.0.1:port."""
    cmd = [a.replace(MOUNT_ROOT, str(root)) for a in cmd]
    cmd[cmd.index("--server") + 1] = f"127.0.0.1:{port}"
    return subprocess.run([str(binary), *cmd[1:]], capture_output=True, text=True)


def assert_probes_serve(binary: Path, deployment: dict, root: Path, port: str) -> None:
    """Every probe of the Deployment answers SERVING against the server on `port`."""
    for name, cmd in probes(deployment).items():
        result = run_probe(binary, cmd, root, port)
        assert result.returncode == 0 and result.stdout.strip() == "SERVING", (
            name, result.stdout, result.stderr)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")
def test_the_probe_command_passes_against_a_server_with_the_overlays_settings(
    binary: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The Secrets' files, where the pod would have them (under tmp_path instead of /etc).
    root = tmp_path / "etc"
    deployment = secure_deployment()
    command = probes(deployment)["readinessProbe"]
    write_secrets(deployment, root)
    values = env(deployment)
    for name in ("REWARD_TLS_CERT", "REWARD_TLS_KEY", "REWARD_API_KEY_FILE"):
        monkeypatch.setenv(name, str(values[name]).replace(MOUNT_ROOT, str(root)))
    with LocalServer(binary, MODEL, ["--threads", "1"]).start() as server:
        port = server.address.rsplit(":", 1)[1]
        assert_probes_serve(binary, deployment, root, port)
        # A probe that does not check the certificate's name fails: the name is what the
        # overlay's comment tells the certificate to carry.
        wrong = copy.copy(command)
        wrong[wrong.index("--tls-server-name") + 1] = "someone-else"
        result = run_probe(binary, wrong, root, port)
        assert result.returncode == 1 and "certificate" in result.stderr.lower(), result.stderr
