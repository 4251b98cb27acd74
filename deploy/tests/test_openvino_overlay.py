"""The OpenVINO deployment: deploy/components/openvino, deploy/k8s-openvino (the base plus it) and
deploy/k8s-secure-openvino (the base plus it and deploy/components/secure).

No cluster is here, so the overlay is checked as kustomize renders it (stack.kustomize_build,
compared with `kubectl kustomize` where installed) and validated strictly; its device is `auto`
(the server's default, what the image's documented `docker run` gets), with no precision pinned;
its pods prefer, and do not require, AMX nodes; its memory fits OpenVINO's measured footprint; it
stacks with the secure component in either order. Then its settings start the real server, which
auto puts on OpenVINO (the onnxruntime-openvino wheel's library from .venv-openvino, skipped
without it: `make test` installs it) in bf16 where this CPU has it, alone and with the secure
component's TLS, whose probe commands must find it SERVING.
"""

from __future__ import annotations

import copy
import re
import shutil
import subprocess
import time
from pathlib import Path

import kubernetes_validate
import numpy as np
import pytest
import yaml
from reward_client import RewardClient
from reward_client.testing import LocalServer
from stack import (
    REPO,
    by_kind,
    container,
    kubectl_kustomize,
    kustomize_build,
    overlay_of,
    rendered_deployment,
    wheel_library,
)
from stack import container_env as env
from test_dockerfile import cpu_has_bf16, documented, provider_reason, run_env, server_default
from test_manifests import VERSIONS
from test_secure_overlay import MOUNT_ROOT, assert_probes_serve, probes, secure_deployment, write_secrets

BASE = REPO / "deploy" / "k8s"
OPENVINO = REPO / "deploy" / "k8s-openvino"
SECURE_OPENVINO = REPO / "deploy" / "k8s-secure-openvino"
COMPONENT = REPO / "deploy" / "components" / "openvino"
MODEL = REPO / "models" / "snake-clip"
VIT_B32 = REPO / "bench-models" / "vit-b32"
# The label Node Feature Discovery puts on nodes whose CPUs have AMX with bf16.
AMX_LABEL = "feature.node.kubernetes.io/cpu-cpuid.AMXBF16"
# ViT-B/32's peak RSS on OpenVINO, as openvino.yaml's comment measured it (2255 MiB at bf16,
# 2281 MiB at f32, 2269 MiB for a debug build at bf16, with room to spare), in place of the base's
# 1.0 GB on the CPU provider.
OPENVINO_MODEL_BYTES = 2.5e9
IMAGE_TENSOR_BYTES = 12 * 224**2  # one queued ViT-B/32 input, 3 x 224 x 224 float32


def kustomization(root: Path) -> dict:
    return yaml.safe_load((root / "kustomization.yaml").read_text())


def openvino_deployment(root: Path = OPENVINO) -> dict:
    """The Deployment of an overlay (k8s-openvino unless told) as kustomize renders it."""
    return rendered_deployment(kustomize_build(root))


def base_deployment() -> dict:
    """The base's Deployment as kustomize renders it."""
    return rendered_deployment(kustomize_build(BASE))


def patches() -> dict[str, list | dict]:
    """The component's patches by file name: a JSON patch (a list) or a strategic-merge patch."""
    return {p["path"]: yaml.safe_load((COMPONENT / p["path"]).read_text())
            for p in kustomization(COMPONENT)["patches"]}


def quantity(value: str) -> float:
    """A Kubernetes memory quantity in bytes (the suffixes the manifests use)."""
    units = {"Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "": 1}
    number, unit = re.fullmatch(r"(\d+)([KMG]i)?", value).groups()  # type: ignore[union-attr]
    return int(number) * units[unit or ""]


def openvino_library() -> Path:
    """The onnxruntime-openvino wheel's library in .venv-openvino; skips when it is absent."""
    library = wheel_library(Path(".venv-openvino"))
    if library is None:
        pytest.skip("no onnxruntime-openvino wheel in .venv-openvino (`make openvino-venv`; "
                    "`make test` installs it)")
    return library


def local_env(deployment: dict, library: Path) -> dict[str, str]:
    """A Deployment's environment as a server on this machine gets it: one thread for the CPU
    limit's, loopback listeners on free ports, and the OpenVINO wheel's library."""
    values = {k: str(v) for k, v in env(deployment).items() if v is not None}
    values["REWARD_THREADS"] = "1"
    values["REWARD_LISTEN"] = "127.0.0.1:0"
    values["REWARD_METRICS_LISTEN"] = "127.0.0.1:0"
    values["ORT_DYLIB_PATH"] = str(library)
    return values


# ---------------------------------------------------------------------------------------------
# The render


@pytest.mark.parametrize(
    ("overlay", "components"),
    [(OPENVINO, ["../components/openvino"]),
     (SECURE_OPENVINO, ["../components/openvino", "../components/secure"])],
)
def test_each_overlay_is_the_base_plus_components(overlay: Path, components: list[str]) -> None:
    k = kustomization(overlay)
    assert (k["apiVersion"], k["kind"]) == ("kustomize.config.k8s.io/v1beta1", "Kustomization")
    assert set(k) == {"apiVersion", "kind", "resources", "components"}, "the components own it all"
    assert k["resources"] == ["../k8s"] and k["components"] == components


def test_the_component_pins_the_openvino_image() -> None:
    c = kustomization(COMPONENT)
    assert (c["apiVersion"], c["kind"]) == ("kustomize.config.k8s.io/v1alpha1", "Component")
    assert "resources" not in c
    for entry in c["patches"]:
        assert entry["target"] == {"kind": "Deployment", "name": "reward-server"}
    (image,) = c["images"]
    (base_image,) = kustomization(BASE)["images"]
    assert image["name"] == base_image["name"]
    # The crate's version, as the base's tag, marked as the OpenVINO build; never `latest`.
    assert image["newTag"] == f"{base_image['newTag']}-openvino"
    assert container(openvino_deployment())["image"] == f"{image['name']}:{image['newTag']}"


@pytest.mark.parametrize("version", VERSIONS)
def test_the_deployment_validates_strictly(version: str) -> None:
    kubernetes_validate.validate(openvino_deployment(), version, strict=True)


def test_kubectl_kustomize_renders_the_same_and_the_rest_is_the_bases() -> None:
    rendered = kubectl_kustomize(OPENVINO)
    if rendered is None:
        pytest.skip("kubectl is not installed (stack.kustomize_build renders alone)")
    assert by_kind(rendered) == by_kind(kustomize_build(OPENVINO))
    others = [d for d in kustomize_build(OPENVINO) if d["kind"] != "Deployment"]
    assert others == [d for d in kustomize_build(BASE) if d["kind"] != "Deployment"]


def test_the_device_is_auto_appended_to_env_keeping_the_bases_order() -> None:
    # A strategic merge would move the base's variables and so change the pod template of a
    # running Deployment: the JSON patch only appends. auto picks OpenVINO and its precision
    # itself, so no precision is pinned (a CPU without hardware bf16 gets fp32).
    deployment, base = openvino_deployment(), base_deployment()
    assert container(deployment)["env"] == container(base)["env"] + [
        {"name": "REWARD_DEVICE", "value": "auto"},
    ]
    assert "REWARD_OPENVINO_PRECISION" not in env(deployment)
    for patch in patches().values():
        if isinstance(patch, list):
            assert all(op["op"] == "add" and op["path"].endswith("/env/-") for op in patch), patch
        else:
            (c,) = patch["spec"]["template"]["spec"]["containers"]
            assert "env" not in c


def test_every_env_variable_is_a_server_flag(binary: Path) -> None:
    help_text = subprocess.run([binary, "--help"], capture_output=True, text=True, check=True).stdout
    known = set(re.findall(r"\[env: (\w+)=", help_text))
    used = set(env(openvino_deployment()))
    assert "REWARD_DEVICE" in used
    assert used <= known, f"not server flags: {sorted(used - known)}"


def test_the_settings_are_the_images_documented_docker_run(binary: Path) -> None:
    # The Dockerfile bakes no device in: the component sets what its header's `docker run` gets,
    # for the tag it builds (no `-e`, so the server's default, auto), and says so explicitly.
    build, run = documented("openvino")
    values = env(openvino_deployment())
    assert {k: values[k] for k in run_env(run)} == run_env(run)
    assert values["REWARD_DEVICE"] == run_env(run).get("REWARD_DEVICE", server_default(binary, "device"))
    assert container(openvino_deployment())["image"] == build[build.index("-t") + 1]


def test_the_pods_run_on_any_node_and_prefer_amx() -> None:
    # auto gives each node the precision its CPU has in hardware (fp32 on AVX-512 without AMX,
    # where pinned bf16 would be emulated at about 1/30 of f32), so no node is excluded; AMX
    # nodes, where bf16 pays most, are preferred.
    pod = openvino_deployment()["spec"]["template"]["spec"]
    base_pod = base_deployment()["spec"]["template"]["spec"]
    affinity = pod["affinity"]
    assert set(affinity) == {"nodeAffinity"}
    node = affinity["nodeAffinity"]
    assert set(node) == {"preferredDuringSchedulingIgnoredDuringExecution"}, "nothing required"
    (term,) = node["preferredDuringSchedulingIgnoredDuringExecution"]
    assert 1 <= term["weight"] <= 100
    assert term["preference"] == {
        "matchExpressions": [{"key": AMX_LABEL, "operator": "In", "values": ["true"]}]}
    # Nothing else narrows where the pods may run: any x86-64 node still takes them.
    for key in ("nodeSelector", "tolerations"):
        assert pod.get(key) == base_pod.get(key), key
    assert pod["topologySpreadConstraints"] == base_pod["topologySpreadConstraints"]


def test_the_worst_case_memory_fits_the_limit_and_the_cores_are_the_bases() -> None:
    # docs/resource-bounds.md, "Peak memory", with OpenVINO's M_model in place of the CPU provider's.
    deployment, base = openvino_deployment(), base_deployment()
    values = {k: int(str(v)) for k, v in env(deployment).items()
              if k in ("REWARD_MAX_BATCH", "REWARD_QUEUE_SIZE", "REWARD_MAX_INFLIGHT_REQUEST_BYTES",
                       "REWARD_MAX_DECODE_BYTES", "REWARD_TEXT_CACHE_BYTES")}
    peak = (
        OPENVINO_MODEL_BYTES
        + 3 * values["REWARD_MAX_INFLIGHT_REQUEST_BYTES"]
        + values["REWARD_MAX_DECODE_BYTES"]
        + (values["REWARD_QUEUE_SIZE"] + 2 * values["REWARD_MAX_BATCH"]) * IMAGE_TENSOR_BYTES
        + values["REWARD_TEXT_CACHE_BYTES"]
        + 64 * 2**20
    )
    resources, base_resources = container(deployment)["resources"], container(base)["resources"]
    limit = quantity(resources["limits"]["memory"])
    assert peak < limit, f"{peak / 1e9:.2f} GB worst case over the {limit / 1e9:.2f} GB limit"
    # The base's 2 Gi is below OpenVINO's model alone.
    assert quantity(base_resources["limits"]["memory"]) < OPENVINO_MODEL_BYTES < limit
    assert resources["requests"] == resources["limits"], "Guaranteed QoS: requests equal limits"
    for side in ("requests", "limits"):
        assert resources[side]["cpu"] == base_resources[side]["cpu"], "REWARD_THREADS follows it"
    comment = (COMPONENT / "openvino.yaml").read_text()
    assert f"{OPENVINO_MODEL_BYTES / 1e9:.1f} GB" in comment and f"= {peak / 1e9:.1f} GB" in comment


def test_the_probes_and_the_security_settings_are_the_bases() -> None:
    # OpenVINO compiles each tower at start-up: 0.8 s for snake-clip, 6 s for ViT-B/32 on two
    # cores here (the CPU provider: 0.3 s and 2 s), well inside the base's 2-minute startup budget.
    deployment, base = openvino_deployment(), base_deployment()
    c, b = container(deployment), container(base)
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert c[probe] == b[probe], probe
    pod, base_pod = deployment["spec"]["template"]["spec"], base["spec"]["template"]["spec"]
    assert c["securityContext"] == b["securityContext"]
    for key in ("securityContext", "serviceAccountName", "automountServiceAccountToken",
                "terminationGracePeriodSeconds"):
        assert pod[key] == base_pod[key], key


# ---------------------------------------------------------------------------------------------
# With the secure component


def normalized(deployment: dict) -> dict:
    """A Deployment with its keyed lists as maps: what does not depend on their order."""
    d = copy.deepcopy(deployment)
    pod, c = d["spec"]["template"]["spec"], container(d)
    c["env"] = {e["name"]: e for e in c["env"]}
    c["volumeMounts"] = {m["mountPath"]: m for m in c.get("volumeMounts", [])}
    pod["volumes"] = {v["name"]: v for v in pod.get("volumes", [])}
    return d


def stacked(tmp_path: Path) -> dict:
    """deploy/k8s-secure-openvino's Deployment, after checking that an overlay listing the two
    components the other way round renders the same and kubectl agrees with both."""
    backward = overlay_of(tmp_path, ["secure", "openvino"], "secure-openvino")
    deployments = []
    for overlay in (SECURE_OPENVINO, backward):
        rendered = kubectl_kustomize(overlay)
        if rendered is not None:
            assert by_kind(rendered) == by_kind(kustomize_build(overlay)), overlay.name
        deployments.append(openvino_deployment(overlay))
    assert normalized(deployments[0]) == normalized(deployments[1])
    return deployments[0]


def test_it_stacks_with_the_secure_component_in_either_order(tmp_path: Path) -> None:
    deployment = stacked(tmp_path)
    for version in VERSIONS:
        kubernetes_validate.validate(deployment, version, strict=True)
    openvino, secure, base = openvino_deployment(), secure_deployment(), base_deployment()
    c, o, s = container(deployment), container(openvino), container(secure)
    # Each component's changes, and no variable changed by both.
    values, base_env = env(deployment), env(base)
    openvino_changes = {k: v for k, v in env(openvino).items() if base_env.get(k, object()) != v}
    secure_changes = {k: v for k, v in env(secure).items() if base_env.get(k, object()) != v}
    assert not set(openvino_changes) & set(secure_changes)
    assert values == {**base_env, **openvino_changes, **secure_changes}
    assert c["image"] == o["image"] and c["resources"] == o["resources"]
    pod = deployment["spec"]["template"]["spec"]
    assert pod["affinity"] == openvino["spec"]["template"]["spec"]["affinity"]
    secure_pod = secure["spec"]["template"]["spec"]
    assert pod["securityContext"] == secure_pod["securityContext"]
    assert normalized(deployment)["spec"]["template"]["spec"]["volumes"] == (
        normalized(secure)["spec"]["template"]["spec"]["volumes"])
    assert c["volumeMounts"] == s["volumeMounts"]
    # The secure component's TLS exec probes, on the base's budget (which OpenVINO's start fits).
    assert probes(deployment) == probes(secure)
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert c[probe] == s[probe], probe
    # The base's other resources come along unchanged.
    others = [d for d in kustomize_build(SECURE_OPENVINO) if d["kind"] != "Deployment"]
    assert others == [d for d in kustomize_build(BASE) if d["kind"] != "Deployment"]


# ---------------------------------------------------------------------------------------------
# Against the real server


def test_the_overlays_settings_serve_on_openvino_in_the_cpus_precision(
    binary: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # auto, with the OpenVINO wheel's library: OpenVINO, in bf16 where this CPU has it in
    # hardware, else fp32, and checked against the CPU provider at start.
    library = openvino_library()
    for name, value in local_env(openvino_deployment(), library).items():
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("REWARD_ORT_LIB", raising=False)
    monkeypatch.delenv("REWARD_OPENVINO_PRECISION", raising=False)
    monkeypatch.delenv("REWARD_MIN_FIDELITY", raising=False)
    monkeypatch.setenv("RUST_LOG", "info")
    with LocalServer(binary, MODEL, cwd=REPO) as server:
        with RewardClient(server.address) as client:
            info = client.info()
        reason = provider_reason(server.stderr())
        assert info.device == "openvino:CPU", reason
        precision = "in bf16" if cpu_has_bf16() else "in fp32"
        assert reason.startswith("auto: ") and reason.endswith(precision), reason
        for tower in ("vision", "text"):
            fidelity = server.metric("reward_fidelity", tower=tower)
            assert 0.999 <= fidelity <= 1.0, (tower, fidelity)
        assert info.vision.max_batch == int(env(openvino_deployment())["REWARD_MAX_BATCH"])
        assert server.metric("reward_device_info", provider="openvino:CPU") == 1.0
        assert ("inference=bf16" in server.stderr()) == cpu_has_bf16()


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")
def test_with_the_secure_component_the_tls_probes_pass_against_openvino(
    binary: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Every setting of both components at once (the TLS and key files where the pod would have
    # them, under tmp_path instead of /etc), then each probe's command as the kubelet runs it.
    library = openvino_library()
    deployment = stacked(tmp_path / "overlays")
    root = tmp_path / "etc"
    write_secrets(deployment, root)
    values = local_env(deployment, library)
    for name in ("REWARD_TLS_CERT", "REWARD_TLS_KEY", "REWARD_API_KEY_FILE"):
        values[name] = values[name].replace(MOUNT_ROOT, str(root))
    for name, value in values.items():
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("REWARD_ORT_LIB", raising=False)
    with LocalServer(binary, MODEL, cwd=REPO) as server:
        port = server.address.rsplit(":", 1)[1]
        assert server.metric("reward_device_info", provider="openvino:CPU") == 1.0
        assert_probes_serve(binary, deployment, root, port)


def peak_rss_bytes(pid: int) -> int:
    """A process's peak resident set (VmHWM), in bytes."""
    status = Path(f"/proc/{pid}/status").read_text()
    match = re.search(r"^VmHWM:\s+(\d+) kB$", status, flags=re.M)
    assert match
    return int(match.group(1)) * 1024


def test_vit_b32_on_openvino_fits_the_components_memory_figure(
    binary: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The figure the memory limit is sized with, rechecked where the benchmark model is at hand
    # (`tools/make_bench_model.py`): the overlay's settings on ViT-B/32, full batches and the text tower,
    # then the peak RSS; and the start-up inside the base's startup budget.
    if not (VIT_B32 / "onnx" / "vision_model.onnx").is_file():
        pytest.skip(f"no {VIT_B32.relative_to(REPO)} (tools/make_bench_model.py, docs/performance.md)")
    if "release" not in binary.parts:
        # A debug build spends 15 s of its start-up on the 580 MB model (the CPU provider's too).
        pytest.skip("a release build only: REWARD_SERVER_BIN=target/release/reward-server")
    library = openvino_library()
    deployment = openvino_deployment()
    for name, value in {**local_env(deployment, library), "REWARD_THREADS": "2"}.items():
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("REWARD_ORT_LIB", raising=False)
    startup = container(deployment)["startupProbe"]
    began = time.monotonic()
    with LocalServer(binary, VIT_B32, cwd=REPO, startup_timeout=120) as server:
        started = time.monotonic() - began
        with RewardClient(server.address, timeout=120) as client:
            size = client.info().image_size
            frames = np.random.default_rng(0).integers(0, 256, (32, size, size, 3), dtype=np.uint8)
            client.embed(texts=[f"a robot doing task {i}" for i in range(80)])
            for _ in range(2):
                client.embed(images=frames)
        peak = peak_rss_bytes(server.pid)
    print(f"ViT-B/32 on OpenVINO with the overlay's settings: ready in {started:.1f} s, peak RSS {peak / 2**20:.0f} MiB")
    assert peak < OPENVINO_MODEL_BYTES, f"peak RSS {peak / 2**20:.0f} MiB"
    assert started < startup["periodSeconds"] * startup["failureThreshold"] / 4, started
