"""The secure GPU overlay (deploy/k8s-secure-gpu): the base plus deploy/components/gpu and
deploy/components/secure, so a GPU Deployment with TLS and API keys.

It is rendered with stack.kustomize_build (compared with `kubectl kustomize` in
test_overlay_renders.py, which also checks it is exactly both overlays' changes together). Here:
it validates strictly; it has everything of the GPU overlay's (image, resources, node selector,
tolerations, settings, engine cache) and of the secure one's (Secrets, flags, exec probes), with
the GPU's ten-minute startup budget on the TLS startup probe; and its settings, all of them at
once, start the real server, which its three probe commands find SERVING over TLS.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import kubernetes_validate
import pytest
from reward_client.testing import LocalServer
from stack import MODEL, REPO, container, kustomize_build, rendered_deployment
from stack import container_env as env
from test_gpu_overlay import gpu_deployment, local_env
from test_manifests import VERSIONS
from test_secure_overlay import MOUNT_ROOT, assert_probes_serve, probes, secure_deployment, write_secrets

SECURE_GPU = REPO / "deploy" / "k8s-secure-gpu"
BASE = REPO / "deploy" / "k8s"


def secure_gpu_deployment() -> dict:
    """The overlay's Deployment as kustomize renders it."""
    return rendered_deployment(kustomize_build(SECURE_GPU))


@pytest.mark.parametrize("version", VERSIONS)
def test_the_deployment_validates_strictly(version: str) -> None:
    kubernetes_validate.validate(secure_gpu_deployment(), version, strict=True)


def test_the_base_resources_come_along_unchanged() -> None:
    others = [d for d in kustomize_build(SECURE_GPU) if d["kind"] != "Deployment"]
    assert others == [d for d in kustomize_build(BASE) if d["kind"] != "Deployment"]


def test_it_runs_the_gpu_image_on_one_gpu_on_gpu_nodes() -> None:
    deployment, gpu = secure_gpu_deployment(), gpu_deployment()
    pod, gpu_pod = deployment["spec"]["template"]["spec"], gpu["spec"]["template"]["spec"]
    c = container(deployment)
    assert c["image"] == container(gpu)["image"] and c["image"].endswith("-cuda")
    assert c["resources"] == container(gpu)["resources"]
    assert c["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert pod["nodeSelector"] == gpu_pod["nodeSelector"] == {"nvidia.com/gpu.present": "true"}
    assert pod["tolerations"] == gpu_pod["tolerations"]
    # The GPU's settings and the TLS ones, every variable with the value its overlay gives it
    # (no variable is changed by both).
    values, base = env(deployment), env(rendered_deployment(kustomize_build(BASE)))
    gpu_changes = {k: v for k, v in env(gpu).items() if base.get(k, object()) != v}
    secure_changes = {k: v for k, v in env(secure_deployment()).items() if base.get(k, object()) != v}
    assert not set(gpu_changes) & set(secure_changes)
    assert values == {**base, **gpu_changes, **secure_changes}
    assert values["REWARD_DEVICE"] == "cuda" and values["REWARD_MAX_BATCH"] == "128"


def test_it_mounts_the_secrets_and_the_engine_cache() -> None:
    deployment, gpu, secure = secure_gpu_deployment(), gpu_deployment(), secure_deployment()

    def volumes(d: dict) -> dict[str, dict]:
        return {v["name"]: v for v in d["spec"]["template"]["spec"]["volumes"]}

    def mounts(d: dict) -> dict[str, dict]:
        return {m["mountPath"]: m for m in container(d)["volumeMounts"]}

    assert volumes(deployment) == {**volumes(gpu), **volumes(secure)}
    assert mounts(deployment) == {**mounts(gpu), **mounts(secure)}
    assert {"tls", "api-keys", "tensorrt-cache"} == set(volumes(deployment))
    pod = deployment["spec"]["template"]["spec"]
    assert pod["securityContext"] == secure["spec"]["template"]["spec"]["securityContext"]
    assert pod["securityContext"]["fsGroup"] == pod["securityContext"]["runAsGroup"]
    assert container(deployment)["securityContext"]["readOnlyRootFilesystem"] is True
    # Every flag that names a file points into a mount.
    values = env(deployment)
    for name in ("REWARD_TLS_CERT", "REWARD_TLS_KEY", "REWARD_API_KEY_FILE",
                 "REWARD_TRT_ENGINE_CACHE"):
        path = str(values[name])
        assert any(path == m or path.startswith(m + "/") for m in mounts(deployment)), name


def test_the_probes_speak_tls_and_the_startup_probe_has_the_gpus_budget() -> None:
    deployment, gpu, secure = secure_gpu_deployment(), gpu_deployment(), secure_deployment()
    c, g, s = container(deployment), container(gpu), container(secure)
    assert probes(deployment) == probes(secure)
    assert c["readinessProbe"] == s["readinessProbe"]
    assert c["livenessProbe"] == s["livenessProbe"]
    startup = c["startupProbe"]
    assert "grpc" not in startup, "an exec probe, not also the base's gRPC one"
    assert startup["timeoutSeconds"] == s["startupProbe"]["timeoutSeconds"]
    # Warm-up at every batch size to 128 (and TensorRT's engine builds) needs the GPU's budget.
    assert (startup["periodSeconds"], startup["failureThreshold"]) == (
        g["startupProbe"]["periodSeconds"], g["startupProbe"]["failureThreshold"])
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 600
    # The health command's own timeout stays under the kubelet's, at the GPU's period too.
    command = startup["exec"]["command"]
    timeout = float(command[command.index("--timeout") + 1].rstrip("s"))
    assert timeout < startup["timeoutSeconds"] <= startup["periodSeconds"]


def test_every_env_variable_is_a_server_flag(binary: Path) -> None:
    help_text = subprocess.run([binary, "--help"], capture_output=True, text=True, check=True).stdout
    used = set(env(secure_gpu_deployment()))
    assert used <= set(re.findall(r"\[env: (\w+)=", help_text)), used


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")
def test_the_probes_pass_against_a_server_with_all_the_overlays_settings(
    binary: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Every setting at once (the GPU's with a listed CPU fallback, as this machine has no GPU,
    # and the TLS and key files where the pod would have them, under tmp_path instead of /etc),
    # then each probe's command as the kubelet would run it.
    deployment = secure_gpu_deployment()
    root = tmp_path / "etc"
    write_secrets(deployment, root)
    values = local_env(deployment, tmp_path)
    values["REWARD_DEVICE"] = "cuda,cpu"
    for name in ("REWARD_TLS_CERT", "REWARD_TLS_KEY", "REWARD_API_KEY_FILE"):
        values[name] = values[name].replace(MOUNT_ROOT, str(root))
    for name, value in values.items():
        monkeypatch.setenv(name, value)
    with LocalServer(binary, MODEL, cwd=REPO) as server:
        port = server.address.rsplit(":", 1)[1]
        assert server.metric("reward_device_info", provider="cpu") == 1.0
        assert_probes_serve(binary, deployment, root, port)
