"""The Kubernetes manifests validate against the Kubernetes schemas (kubernetes-validate ships
them, strict: unknown fields fail) and agree with each other, the image and the server's flags."""

from __future__ import annotations

import copy
import re
import subprocess
from pathlib import Path

import kubernetes_validate
import pytest
import yaml
from stack import REPO

K8S = REPO / "deploy" / "k8s"
# The oldest version with GA gRPC probes, and the newest the validator knows.
VERSIONS = ("1.27.0", kubernetes_validate.latest_version())
# The kinds of the base, one manifest each.
KINDS = (
    "Deployment",
    "Service",
    "HorizontalPodAutoscaler",
    "PodDisruptionBudget",
    "NetworkPolicy",
    "ServiceAccount",
)


def resources() -> dict[str, dict]:
    """The base's resources by kind."""
    docs = {}
    for name in yaml.safe_load((K8S / "kustomization.yaml").read_text())["resources"]:
        for doc in yaml.safe_load_all((K8S / name).read_text()):
            docs[doc["kind"]] = doc
    return docs


def container() -> dict:
    """The reward-server container of the Deployment."""
    return resources()["Deployment"]["spec"]["template"]["spec"]["containers"][0]


def test_kustomization_lists_every_manifest() -> None:
    listed = yaml.safe_load((K8S / "kustomization.yaml").read_text())["resources"]
    present = sorted(p.name for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml")
    assert sorted(listed) == present
    assert set(resources()) == set(KINDS)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind", KINDS)
def test_manifest_validates_strictly(kind: str, version: str) -> None:
    kubernetes_validate.validate(resources()[kind], version, strict=True)


def test_the_validator_rejects_a_broken_manifest() -> None:
    broken = copy.deepcopy(resources()["Deployment"])
    broken["spec"]["template"]["spec"]["containers"][0]["livenesProbe"] = {"grpc": {"port": 50051}}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, VERSIONS[-1], strict=True)
    broken = copy.deepcopy(resources()["Service"])
    broken["spec"]["ports"][0]["port"] = "grpc"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, VERSIONS[-1], strict=True)


def test_selectors_and_targets_agree() -> None:
    docs = resources()
    pod_labels = docs["Deployment"]["spec"]["template"]["metadata"]["labels"]
    for selector in (
        docs["Deployment"]["spec"]["selector"]["matchLabels"],
        docs["Service"]["spec"]["selector"],
        docs["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"],
    ):
        assert selector.items() <= pod_labels.items()
    target = docs["HorizontalPodAutoscaler"]["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == (
        "Deployment",
        docs["Deployment"]["metadata"]["name"],
    )
    assert docs["HorizontalPodAutoscaler"]["spec"]["minReplicas"] >= 2, (
        "the PDB needs two pods to allow a drain"
    )


def test_service_is_headless_for_client_side_balancing() -> None:
    service = resources()["Service"]["spec"]
    assert service["clusterIP"] == "None"
    names = {p["name"] for p in container()["ports"]}
    assert {p["targetPort"] for p in service["ports"]} <= names


def test_probes_are_grpc_health_checks_on_the_grpc_port() -> None:
    c = container()
    grpc_port = next(p["containerPort"] for p in c["ports"] if p["name"] == "grpc")
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert c[probe]["grpc"]["port"] == grpc_port, probe
    listen = {e["name"]: e.get("value") for e in c["env"]}["REWARD_LISTEN"]
    assert listen.endswith(f":{grpc_port}")


def test_threads_follow_the_cpu_limit() -> None:
    c = container()
    threads = next(e for e in c["env"] if e["name"] == "REWARD_THREADS")
    field = threads["valueFrom"]["resourceFieldRef"]
    assert field["resource"] == "limits.cpu" and str(field["divisor"]) == "1"
    requests, limits = c["resources"]["requests"], c["resources"]["limits"]
    assert requests == limits, "Guaranteed QoS: requests equal limits"
    assert re.fullmatch(r"\d+", str(limits["cpu"])), "whole cores, so threads == cores exactly"


def test_scrape_annotations_point_at_the_metrics_port() -> None:
    template = resources()["Deployment"]["spec"]["template"]
    annotations = template["metadata"]["annotations"]
    c = template["spec"]["containers"][0]
    metrics_port = next(p["containerPort"] for p in c["ports"] if p["name"] == "metrics")
    assert annotations["prometheus.io/scrape"] == "true"
    assert annotations["prometheus.io/port"] == str(metrics_port)
    assert annotations["prometheus.io/path"] == "/metrics"
    listen = {e["name"]: e.get("value") for e in c["env"]}["REWARD_METRICS_LISTEN"]
    assert listen.endswith(f":{metrics_port}")


def test_pods_run_as_the_images_non_root_user() -> None:
    spec = resources()["Deployment"]["spec"]["template"]["spec"]
    assert spec["securityContext"]["runAsNonRoot"] is True
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    user = re.findall(r"^USER\s+(\d+)", dockerfile, flags=re.M)[-1]
    assert spec["securityContext"]["runAsUser"] == int(user)


def test_every_env_variable_is_a_server_flag(binary: Path) -> None:
    help_text = subprocess.run(
        [binary, "--help"], capture_output=True, text=True, check=True
    ).stdout
    known = set(re.findall(r"\[env: (\w+)=", help_text))
    assert "REWARD_THREADS" in known
    used = {e["name"] for e in container()["env"]}
    assert used <= known, f"not server flags: {sorted(used - known)}"


def test_the_deployment_is_locked_down() -> None:
    docs = resources()
    pod = docs["Deployment"]["spec"]["template"]["spec"]
    assert pod["automountServiceAccountToken"] is False
    account = docs["ServiceAccount"]
    assert pod["serviceAccountName"] == account["metadata"]["name"]
    assert account["automountServiceAccountToken"] is False
    # Ingress only to the named ports, from selected peers.
    policy = docs["NetworkPolicy"]["spec"]
    assert policy["podSelector"]["matchLabels"] == docs["Deployment"]["spec"]["selector"]["matchLabels"]
    assert policy["policyTypes"] == ["Ingress"]
    ports = {p["port"] for rule in policy["ingress"] for p in rule["ports"]}
    assert ports == {p["name"] for p in container()["ports"]}
    assert all(rule["from"] for rule in policy["ingress"])
    # A pinned image tag, the crate's version.
    images = yaml.safe_load((K8S / "kustomization.yaml").read_text())["images"]
    version = re.search(r'^version = "([^"]+)"', (REPO / "Cargo.toml").read_text(), re.M)
    assert version and [i["newTag"] for i in images] == [version.group(1)]

