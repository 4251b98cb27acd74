"""The GPU deployment: deploy/Dockerfile.gpu, the deploy/k8s-gpu overlay (the base plus
deploy/components/gpu) and scripts/gpu-check.sh.

No GPU, Docker engine or cluster is here, so what is checked is what can be without one: the
Dockerfile statically (hadolint, its build stage is the CPU image's, pinned bases, the CUDA
major the onnxruntime-gpu wheel needs, non-root, the health subcommand, the CPU image's ports
and settings); the overlay as kustomize renders it (stack.kustomize_build applies the component's
patches, the render is validated strictly and compared with `kubectl kustomize` where installed;
test_overlay_renders.py holds it to its render from before it was a component); and the settings it
passes against the real server binary, which must accept every one of them and, asked for
`cuda` with the CPU-only library this machine has, stop at start-up with one line naming the
provider and the wheel (and, given onnxruntime-gpu's library through ORT_GPU_LIB, with a line
naming the provider that cannot start). The GPU check script is linted, must refuse to run
without a GPU, passes only flags the binaries have, and its fat-binary pruner is checked on a
synthetic library.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import jsonpatch
import kubernetes_validate
import pytest
import yaml
from reward_client import RewardClient
from reward_client.testing import LocalServer
from stack import (
    MODEL,
    REPO,
    apply_component,
    by_kind,
    container,
    dockerfile_instructions,
    ignored_by,
    kubectl_kustomize,
    kustomize_build,
    rendered_deployment,
)
from stack import container_env as env
from test_manifests import VERSIONS

BASE = REPO / "deploy" / "k8s"
GPU = REPO / "deploy" / "k8s-gpu"
GPU_COMPONENT = REPO / "deploy" / "components" / "gpu"
DOCKERFILE = REPO / "deploy" / "Dockerfile"
GPU_DOCKERFILE = REPO / "deploy" / "Dockerfile.gpu"
GPU_IGNORE = REPO / "deploy" / "Dockerfile.gpu.dockerignore"
CPU_IGNORE = REPO / "deploy" / "Dockerfile.dockerignore"
SCRIPT = REPO / "scripts" / "gpu-check.sh"
# The CUDA major each onnxruntime-gpu release is built for: its CUDA provider's NEEDED entries
# (libcudart.so.13, libcublas.so.13) and its wheel's `cuda` extra (nvidia-cuda-runtime~=13.0).
# A new ORT_VERSION fails the test until its line is added here, after looking at its wheel.
ONNXRUNTIME_GPU_CUDA_MAJOR = {"1.31.1": 13}
# The host memory ONNX Runtime takes with CUDA, cuDNN, cuBLAS and ViT-B/32 fp32, as
# deploy/components/gpu/gpu.yaml's comment estimates it (not measured: no GPU was at hand).
GPU_HOST_MODEL_BYTES = 2.5e9
IMAGE_TENSOR_BYTES = 12 * 224**2  # one queued ViT-B/32 input, 3 x 224 x 224 float32


# ---------------------------------------------------------------------------------------------
# Dockerfile.gpu


def stages(path: Path) -> list[list[tuple[str, str]]]:
    """The instructions of each stage, FROM first, in order."""
    out: list[list[tuple[str, str]]] = []
    for op, args in dockerfile_instructions(path):
        if op == "FROM":
            out.append([])
        if out:
            out[-1].append((op, args))
    return out


def global_args(path: Path) -> dict[str, str]:
    """The ARG defaults declared before the first FROM."""
    args = {}
    for op, a in dockerfile_instructions(path):
        if op == "FROM":
            break
        if op == "ARG" and "=" in a:
            name, value = a.split("=", 1)
            args[name] = value
    return args


def resolve(text: str, args: dict[str, str]) -> str:
    """`text` with ${NAME} replaced by the ARG defaults."""
    return re.sub(r"\$\{(\w+)\}", lambda m: args[m.group(1)], text)


def rules(ignore_file: Path) -> list[str]:
    """An ignore file's rules, comments dropped."""
    lines = ignore_file.read_text().splitlines()
    return [r.strip() for r in lines if r.strip() and not r.startswith("#")]


def env_instructions(stage: list[tuple[str, str]]) -> dict[str, str]:
    """NAME=VALUE pairs of a stage's ENV instructions."""
    text = " ".join(a for op, a in stage if op == "ENV")
    return dict(re.findall(r"\b(\w+)=(\S+)", text))


def test_hadolint_finds_nothing_in_the_gpu_dockerfile() -> None:
    hadolint = shutil.which("hadolint") or str(Path(sys.executable).parent / "hadolint")
    result = subprocess.run(
        [hadolint, "--failure-threshold", "info", str(GPU_DOCKERFILE)], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_the_build_stage_is_the_cpu_images_and_builds_only_the_server() -> None:
    # Same inputs, same command: what the CPU image's tests check about the build holds here too.
    gpu_build, cpu_build = stages(GPU_DOCKERFILE)[0], stages(DOCKERFILE)[0]
    assert gpu_build == cpu_build
    (build,) = [a for op, a in gpu_build if op == "RUN" and "cargo build" in a]
    assert "-p reward-server --bin reward-server" in build and "--workspace" not in build
    assert "--locked" in build


def test_every_copied_path_exists_and_is_in_the_gpu_build_context() -> None:
    args = global_args(GPU_DOCKERFILE)
    for stage in stages(GPU_DOCKERFILE):
        args.update(
            {a.split("=")[0]: a.split("=", 1)[1] for op, a in stage if op == "ARG" and "=" in a}
        )
        for op, arguments in stage:
            if op != "COPY" or "--from=" in arguments:
                continue
            *sources, _ = arguments.split()
            for source in sources:
                source = resolve(source, args)
                assert (REPO / source).exists(), f"COPY {source}: no such path in the repository"
                assert not ignored_by(source, GPU_IGNORE), f"COPY {source}: excluded by {GPU_IGNORE.name}"
    # The same context as the CPU image: the heavy folders stay out.
    assert rules(GPU_IGNORE) == rules(CPU_IGNORE)
    for heavy in ("target", ".venv", "bench-models", "target/release/reward-server"):
        assert ignored_by(heavy, GPU_IGNORE), f"{heavy} would be sent to the build"


def test_every_base_image_is_pinned_and_the_runtime_is_cuda_with_cudnn() -> None:
    args = global_args(GPU_DOCKERFILE)
    bases = [resolve(a.split()[0], args) for op, a in dockerfile_instructions(GPU_DOCKERFILE) if op == "FROM"]
    for base in bases:
        name, _, tag = base.partition(":")
        assert tag and tag != "latest" and re.match(r"\d", tag), f"{base}: pin a version tag"
    runtime = bases[-1]
    assert re.fullmatch(r"nvidia/cuda:\d+\.\d+\.\d+-cudnn-runtime-ubuntu\d+\.\d+", runtime), runtime


def test_versions_match_the_repository_and_the_wheels_cuda() -> None:
    gpu, cpu = global_args(GPU_DOCKERFILE), global_args(DOCKERFILE)
    makefile = (REPO / "Makefile").read_text()
    ort = gpu["ORT_VERSION"]
    assert re.search(rf"^ORT_VERSION \?= {re.escape(ort)}$", makefile, flags=re.M)
    assert (gpu["RUST_VERSION"], gpu["PYTHON_VERSION"]) == (cpu["RUST_VERSION"], cpu["PYTHON_VERSION"])
    assert ort in ONNXRUNTIME_GPU_CUDA_MAJOR, (
        f"onnxruntime-gpu {ort}: look up the CUDA major its wheel needs and add it above"
    )
    assert int(gpu["CUDA_VERSION"].split(".")[0]) == ONNXRUNTIME_GPU_CUDA_MAJOR[ort]


def test_the_library_and_its_providers_come_from_the_onnxruntime_gpu_wheel() -> None:
    by_name = {s[0][1].split()[-1]: s for s in stages(GPU_DOCKERFILE) if " AS " in s[0][1]}
    install = " ".join(a for op, a in by_name["onnxruntime"] if op == "RUN")
    assert '"onnxruntime-gpu==${ORT_VERSION}"' in install and "--no-deps" in install
    # ONNX Runtime loads its providers from its own library's folder: all of them go to /out.
    for library in (
        "libonnxruntime.so.${ORT_VERSION}",
        "libonnxruntime_providers_shared.so",
        "libonnxruntime_providers_cuda.so",
        "libonnxruntime_providers_tensorrt.so",
    ):
        assert f"/wheel/onnxruntime/capi/{library}" in install, library
    runtime = stages(GPU_DOCKERFILE)[-1]
    assert ("COPY", "--from=onnxruntime /out/ /opt/onnxruntime/lib/") in runtime
    env = env_instructions(runtime)
    assert env["ORT_DYLIB_PATH"] == "/opt/onnxruntime/lib/libonnxruntime.so.${ORT_VERSION}"


def test_the_gpu_runtime_is_non_root_with_the_health_subcommand(binary: Path) -> None:
    gpu, cpu = stages(GPU_DOCKERFILE)[-1], stages(DOCKERFILE)[-1]
    users = [a for op, a in gpu if op == "USER"]
    assert users and users[-1] == [a for op, a in cpu if op == "USER"][-1]
    assert users[-1].split(":")[0] not in ("0", "root")
    useradd = [a for op, a in gpu if op == "RUN" and "useradd" in a]
    assert useradd == [a for op, a in cpu if op == "RUN" and "useradd" in a]
    healthcheck = " ".join(a for op, a in gpu if op == "HEALTHCHECK")
    command = json.loads(healthcheck.split("CMD", 1)[1])
    assert command[:2] == ["reward-server", "health"] and "127.0.0.1:50051" in command
    probe = subprocess.run([binary, *command[1:], "--help"], capture_output=True, text=True)
    assert probe.returncode == 0, probe.stderr
    # Warm-up runs before the server listens: the start period must cover it.
    start = re.search(r"--start-period=(\d+)s", healthcheck)
    assert start and int(start.group(1)) >= 120
    assert "pip" not in " ".join(a for op, a in gpu if op == "RUN")
    assert [a for op, a in gpu if op == "ENTRYPOINT"] == ['["reward-server"]']


def test_the_gpu_image_has_the_cpu_images_ports_and_settings_plus_cuda(binary: Path) -> None:
    gpu, cpu = stages(GPU_DOCKERFILE)[-1], stages(DOCKERFILE)[-1]
    exposed = [a for op, a in gpu if op == "EXPOSE"]
    assert exposed == [a for op, a in cpu if op == "EXPOSE"]
    gpu_env, cpu_env = env_instructions(gpu), env_instructions(cpu)
    reward = {k: v for k, v in gpu_env.items() if k.startswith("REWARD_")}
    assert reward == {**{k: v for k, v in cpu_env.items() if k.startswith("REWARD_")},
                      "REWARD_DEVICE": "cuda"}
    help_text = subprocess.run([binary, "--help"], capture_output=True, text=True, check=True).stdout
    assert set(reward) <= set(re.findall(r"\[env: (\w+)=", help_text))
    # The image and the overlay agree on the device.
    assert env(gpu_deployment())["REWARD_DEVICE"] == reward["REWARD_DEVICE"]


# ---------------------------------------------------------------------------------------------
# The k8s-gpu overlay


def kustomization() -> dict:
    """The overlay's kustomization.yaml."""
    return yaml.safe_load((GPU / "kustomization.yaml").read_text())


def component() -> dict:
    """The GPU component's kustomization.yaml."""
    return yaml.safe_load((GPU_COMPONENT / "kustomization.yaml").read_text())


def base_deployment() -> dict:
    """The base Deployment."""
    return yaml.safe_load((BASE / "deployment.yaml").read_text())


def patches() -> dict[str, list | dict]:
    """The component's patches of the Deployment by file name: a JSON patch (a list) or a
    strategic-merge patch (a Deployment)."""
    return {p["path"]: yaml.safe_load((GPU_COMPONENT / p["path"]).read_text())
            for p in component()["patches"]}


def patch_operations() -> list[dict]:
    """The component's JSON patch (of the Deployment's env)."""
    (operations,) = [p for p in patches().values() if isinstance(p, list)]
    return operations


def gpu_deployment(base: dict | None = None) -> dict:
    """The overlay's Deployment as kustomize renders it, or the component applied to `base`."""
    if base is None:
        return rendered_deployment(kustomize_build(GPU))
    return rendered_deployment(apply_component([base], GPU_COMPONENT))


def test_the_overlay_is_the_base_plus_the_component_with_a_pinned_gpu_image() -> None:
    k = kustomization()
    assert k["resources"] == ["../k8s"]
    assert k["components"] == ["../components/gpu"]
    assert not {"patches", "images"} & set(k), "the component owns the overlay's changes"
    c = component()
    assert (c["apiVersion"], c["kind"]) == ("kustomize.config.k8s.io/v1alpha1", "Component")
    for patch in c["patches"]:
        assert patch["target"] == {"kind": "Deployment", "name": base_deployment()["metadata"]["name"]}
    (image,) = c["images"]
    base_images = yaml.safe_load((BASE / "kustomization.yaml").read_text())["images"]
    (base_image,) = base_images
    assert image["name"] == base_image["name"] == container(base_deployment())["image"]
    # The crate's version, as the base's tag, marked as the GPU build; never `latest`.
    assert image["newTag"] == f"{base_image['newTag']}-cuda"
    assert container(gpu_deployment())["image"] == f"{image['name']}:{image['newTag']}"


@pytest.mark.parametrize("version", VERSIONS)
def test_the_patched_deployment_validates_strictly(version: str) -> None:
    kubernetes_validate.validate(gpu_deployment(), version, strict=True)


def test_kustomize_renders_what_the_tests_check() -> None:
    rendered = kubectl_kustomize(GPU)
    if rendered is None:
        pytest.skip("kubectl is not installed (stack.kustomize_build still renders the overlay)")
    assert by_kind(rendered) == by_kind(kustomize_build(GPU))
    # The base's other resources come along unchanged.
    assert {d["kind"] for d in rendered} >= {"Service", "HorizontalPodAutoscaler", "NetworkPolicy"}


def test_a_reordered_base_makes_the_patch_fail_instead_of_changing_the_wrong_variable() -> None:
    base = base_deployment()
    variables = container(base)["env"]
    variables[2], variables[3] = variables[3], variables[2]
    with pytest.raises(jsonpatch.JsonPatchTestFailed):
        gpu_deployment(base)
    # Every replacement of an env entry is guarded by a test of its name, and new entries are
    # appended, so the secure component's appended entries never shift what is replaced.
    operations = patch_operations()
    for i, op in enumerate(operations):
        assert "/env/" in op["path"], "the JSON patch is the env's; the rest is strategic"
        if op["op"] == "replace":
            guard = operations[i - 1]
            assert guard["op"] == "test" and guard["path"] == op["path"].rsplit("/", 1)[0] + "/name"
        elif op["op"] == "add":
            assert op["path"].endswith("/env/-"), op
        else:
            assert op["op"] == "test", op


def test_each_pod_gets_one_gpu_on_a_gpu_node() -> None:
    deployment = gpu_deployment()
    pod = deployment["spec"]["template"]["spec"]
    resources = container(deployment)["resources"]
    assert resources["limits"]["nvidia.com/gpu"] == 1
    assert resources["requests"] == resources["limits"], "Guaranteed QoS: requests equal limits"
    assert re.fullmatch(r"\d+", str(resources["limits"]["cpu"])), "whole cores, threads == cores"
    assert pod["nodeSelector"] == {"nvidia.com/gpu.present": "true"}
    toleration = {"key": "nvidia.com/gpu", "operator": "Exists", "effect": "NoSchedule"}
    assert toleration in pod["tolerations"]
    # REWARD_THREADS still follows the (new) CPU limit.
    threads = next(e for e in container(deployment)["env"] if e["name"] == "REWARD_THREADS")
    assert threads["valueFrom"]["resourceFieldRef"]["resource"] == "limits.cpu"


def test_the_device_is_cuda_with_no_cpu_fallback_and_gpu_sized_batches() -> None:
    values = env(gpu_deployment())
    assert values["REWARD_DEVICE"] == "cuda", "a GPU pod fails loudly rather than serving on CPU"
    assert "cpu" not in str(values["REWARD_DEVICE"]).split(",")
    assert int(str(values["REWARD_MAX_BATCH"])) == 128  # the server's GPU default
    assert int(str(values["REWARD_QUEUE_SIZE"])) >= 2 * int(str(values["REWARD_MAX_BATCH"]))
    assert values["REWARD_ORT_SPINNING"] == "false"


def quantity(value: str) -> float:
    """A Kubernetes memory quantity in bytes (the suffixes the manifests use)."""
    units = {"Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "": 1}
    number, unit = re.fullmatch(r"(\d+)([KMG]i)?", value).groups()  # type: ignore[union-attr]
    return int(number) * units[unit or ""]


def test_the_worst_case_memory_fits_the_limit() -> None:
    # docs/resource-bounds.md, "Peak memory", with the overlay's settings and gpu.yaml's host estimate.
    deployment = gpu_deployment()
    values = {k: int(str(v)) for k, v in env(deployment).items()
              if k in ("REWARD_MAX_BATCH", "REWARD_QUEUE_SIZE", "REWARD_MAX_INFLIGHT_REQUEST_BYTES",
                       "REWARD_MAX_DECODE_BYTES", "REWARD_TEXT_CACHE_BYTES")}
    peak = (
        GPU_HOST_MODEL_BYTES
        + 3 * values["REWARD_MAX_INFLIGHT_REQUEST_BYTES"]
        + values["REWARD_MAX_DECODE_BYTES"]
        + (values["REWARD_QUEUE_SIZE"] + 2 * values["REWARD_MAX_BATCH"]) * IMAGE_TENSOR_BYTES
        + values["REWARD_TEXT_CACHE_BYTES"]
        + 64 * 2**20
    )
    limit = quantity(container(deployment)["resources"]["limits"]["memory"])
    assert peak < limit, f"{peak / 1e9:.2f} GB worst case over the {limit / 1e9:.2f} GB limit"
    assert limit > quantity(container(base_deployment())["resources"]["limits"]["memory"])
    # The comment's figures are the ones used here.
    comment = (GPU_COMPONENT / "gpu.yaml").read_text()
    assert f"{GPU_HOST_MODEL_BYTES / 1e9:.1f} GB" in comment and f"= {peak / 1e9:.1f} GB" in comment


def test_the_startup_probe_allows_minutes_for_warm_up_and_probes_stay_grpc_health() -> None:
    deployment, base = gpu_deployment(), base_deployment()
    c, b = container(deployment), container(base)
    startup, base_startup = c["startupProbe"], b["startupProbe"]
    budget = startup["periodSeconds"] * startup["failureThreshold"]
    assert budget >= 600 and budget > base_startup["periodSeconds"] * base_startup["failureThreshold"]
    grpc_port = next(p["containerPort"] for p in c["ports"] if p["name"] == "grpc")
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        # Kubernetes' gRPC probe asks grpc.health.v1, the service `reward-server health` (the
        # image's HEALTHCHECK) asks too.
        assert c[probe]["grpc"] == {"port": grpc_port}, probe
    assert c["readinessProbe"] == b["readinessProbe"] and c["livenessProbe"] == b["livenessProbe"]


def test_the_engine_cache_is_a_writable_volume_and_the_root_stays_read_only() -> None:
    deployment = gpu_deployment()
    pod = deployment["spec"]["template"]["spec"]
    volumes = {v["name"]: v for v in pod["volumes"]}
    mounts = {m["mountPath"]: m for m in container(deployment)["volumeMounts"]}
    cache = str(env(deployment)["REWARD_TRT_ENGINE_CACHE"])
    assert cache in mounts and not mounts[cache].get("readOnly", False)
    assert "emptyDir" in volumes[mounts[cache]["name"]]
    assert volumes[mounts[cache]["name"]]["emptyDir"].get("sizeLimit")
    assert container(deployment)["securityContext"]["readOnlyRootFilesystem"] is True


def test_the_security_settings_are_the_bases() -> None:
    deployment, base = gpu_deployment(), base_deployment()
    pod, base_pod = deployment["spec"]["template"]["spec"], base["spec"]["template"]["spec"]
    assert pod["securityContext"] == base_pod["securityContext"]
    assert container(deployment)["securityContext"] == container(base)["securityContext"]
    for key in ("serviceAccountName", "automountServiceAccountToken", "terminationGracePeriodSeconds"):
        assert pod[key] == base_pod[key], key
    user = re.findall(r"^USER\s+(\d+)", GPU_DOCKERFILE.read_text(), flags=re.M)[-1]
    assert pod["securityContext"]["runAsUser"] == int(user)


def test_every_env_variable_is_a_server_flag(binary: Path) -> None:
    help_text = subprocess.run([binary, "--help"], capture_output=True, text=True, check=True).stdout
    known = set(re.findall(r"\[env: (\w+)=", help_text))
    used = set(env(gpu_deployment()))
    assert {"REWARD_DEVICE", "REWARD_TRT_ENGINE_CACHE"} <= used
    assert used <= known, f"not server flags: {sorted(used - known)}"


def local_env(deployment: dict, tmp_path: Path) -> dict[str, str]:
    """The overlay's environment as a server on this machine gets it: the CPU limit's threads
    as 1, loopback listeners on free ports, the engine cache under tmp_path."""
    values = {k: str(v) for k, v in env(deployment).items() if v is not None}
    values["REWARD_THREADS"] = "1"
    values["REWARD_LISTEN"] = "127.0.0.1:0"
    values["REWARD_METRICS_LISTEN"] = "127.0.0.1:0"
    cache = tmp_path / "tensorrt"
    cache.mkdir()
    values["REWARD_TRT_ENGINE_CACHE"] = str(cache)
    return values


def test_cuda_stops_start_up_in_one_line_on_this_cpu_only_machine(
    binary: Path, tmp_path: Path
) -> None:
    # What a GPU pod does when its library or GPU is missing: exit non-zero at once, with one
    # line naming the provider and the wheel (tests/startup.rs checks the same with flags).
    values = local_env(gpu_deployment(), tmp_path)
    result = subprocess.run(
        [str(binary), "--model", str(MODEL)],
        env={**os.environ, **values, "RUST_LOG": "error"},
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode != 0, "cuda started on the CPU-only library"
    assert "panicked" not in result.stderr, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, f"not one line: {result.stderr!r}"
    line = lines[0]
    assert "CUDAExecutionProvider" in line and "onnxruntime-gpu" in line, result.stderr
    assert "--device cuda" in line, line


def test_the_overlays_settings_serve_with_a_listed_cpu_fallback(
    binary: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Every other setting of the overlay is accepted by the real server: with `cuda,cpu` it
    # starts on this machine and reports the CPU, at the overlay's batch size.
    values = local_env(gpu_deployment(), tmp_path)
    for name, value in {**values, "REWARD_DEVICE": "cuda,cpu"}.items():
        monkeypatch.setenv(name, value)
    # `with` starts the server (calling .start() as well would start, and leak, a second one).
    with LocalServer(binary, MODEL, cwd=REPO) as server:
        client = RewardClient(server.address)
        try:
            info = client.info()
        finally:
            client.close()
        assert info.device == "cpu"
        assert info.vision.max_batch == int(values["REWARD_MAX_BATCH"])
        assert server.metric("reward_device_info", provider="cpu") == 1.0
        assert "trying the next one of --device" in server.stderr()


# ---------------------------------------------------------------------------------------------
# scripts/gpu-check.sh


def test_the_gpu_check_script_is_valid_bash_and_shellcheck_clean() -> None:
    syntax = subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True, text=True)
    assert syntax.returncode == 0, syntax.stderr
    text = SCRIPT.read_text()
    assert "set -euo pipefail" in text
    assert os.access(SCRIPT, os.X_OK), "chmod +x scripts/gpu-check.sh"
    shellcheck = shutil.which("shellcheck")
    if shellcheck is None:
        pytest.skip("shellcheck is not installed (apt-get install shellcheck)")
    lint = subprocess.run([shellcheck, str(SCRIPT)], capture_output=True, text=True)
    assert lint.returncode == 0, lint.stdout + lint.stderr


def test_the_gpu_check_refuses_to_run_without_a_gpu(tmp_path: Path) -> None:
    if shutil.which("nvidia-smi"):
        pytest.skip("this machine has nvidia-smi: the script would really run")
    result = subprocess.run(
        ["bash", str(SCRIPT)],
        env={**os.environ, "OUT": str(tmp_path)},
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode != 0
    assert "nvidia-smi" in result.stderr.strip().splitlines()[-1], result.stderr
    # It says so in the report too, which is what comes back from a device machine.
    assert "FAIL" in (tmp_path / "gpu-check.txt").read_text()


def fatbin(entries: list[tuple[int, bytes]]) -> bytes:
    """A CUDA fat binary of ELF entries (sm, payload), in the layout the pruner reads."""
    body = b""
    for sm, payload in entries:
        # kind 2 (ELF), version, header size, payload size, three words, the sm, the bitness.
        header = struct.pack("<HHIQIIIII", 2, 0x101, 64, len(payload), 0, 0, 0, sm, 64)
        body += header.ljust(64, b"\0") + payload
    return struct.pack("<IHHQ", 0xBA55ED50, 1, 16, len(body)) + body


def test_the_fatbin_pruner_keeps_only_the_named_architecture(tmp_path: Path) -> None:
    # The optional size cut of `gpu-check.sh stage` (PRUNE_SM): other GPUs' kernels are zeroed in
    # place, so the library keeps its layout and compresses to a fraction.
    blob = b"ELF-before" + fatbin([(80, b"A" * 100), (90, b"B" * 100), (120, b"C" * 50)]) + b"after"
    library = tmp_path / "libfake.so"
    library.write_bytes(blob)
    result = subprocess.run(
        ["bash", str(SCRIPT), "prune-fatbin", str(library), "90"],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 0, result.stderr
    pruned = library.read_bytes()
    assert len(pruned) == len(blob)
    assert b"B" * 100 in pruned and b"A" not in pruned and b"C" * 50 not in pruned
    assert pruned.startswith(b"ELF-before") and pruned.endswith(b"after")
    # A library without the architecture is refused, not emptied.
    library.write_bytes(blob)
    result = subprocess.run(
        ["bash", str(SCRIPT), "prune-fatbin", str(library), "75"],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode != 0 and library.read_bytes() == blob


# What scripts/gpu-check.sh passes to reward-server and to reward-bench.
SCRIPT_SERVER_FLAGS = ("--model", "--listen", "--no-metrics", "--device", "--ort-lib", "--threads",
                       "--trt-engine-cache", "--max-batch")
SCRIPT_BENCH_FLAGS = ("--model", "--device", "--threads", "--seconds", "--rounds", "--callers", "--max-batch",
                      "--server-binary", "--ort-lib", "--python", "--compare-io-binding", "--json")


def test_the_flags_and_settings_the_gpu_check_passes_are_the_binaries(binary: Path) -> None:
    text = SCRIPT.read_text()
    server_help = subprocess.run([binary, "--help"], capture_output=True, text=True, check=True).stdout
    for flag in SCRIPT_SERVER_FLAGS:
        assert flag in text and re.search(rf"^\s+{flag}\b", server_help, flags=re.M), flag
    # The settings it hands reward-bench's server through the environment are server flags too.
    used = set(re.findall(r"\b(REWARD_[A-Z_]+)=", text))
    assert {"REWARD_MAX_CONCURRENT_REQUESTS", "REWARD_TRT_ENGINE_CACHE"} <= used
    assert used <= set(re.findall(r"\[env: (\w+)=", server_help)), used
    bench = binary.parent / "reward-bench"
    if not bench.is_file():
        pytest.skip(f"{bench} is not built")
    bench_help = subprocess.run([bench, "--help"], capture_output=True, text=True, check=True).stdout
    for flag in SCRIPT_BENCH_FLAGS:
        assert flag in text and re.search(rf"^\s+{flag}\b", bench_help, flags=re.M), flag


def gpu_library() -> Path | None:
    """onnxruntime-gpu's libonnxruntime.so when one is at hand: ORT_GPU_LIB, or the wheel that
    `scripts/gpu-check.sh stage` downloads, unpacked into target/gpu-wheel/site."""
    named = os.environ.get("ORT_GPU_LIB")
    if named:
        return Path(named)
    version = re.search(r"^ORT_VERSION \?= (\S+)$", (REPO / "Makefile").read_text(), flags=re.M)
    assert version
    capi = REPO / "target" / "gpu-wheel" / "site" / "onnxruntime" / "capi"
    path = capi / f"libonnxruntime.so.{version.group(1)}"
    return path if path.is_file() else None


@pytest.mark.parametrize(
    ("device", "provider"),
    [("cuda", "CUDAExecutionProvider"), ("tensorrt", "TensorrtExecutionProvider")],
)
def test_with_the_gpu_library_but_no_gpu_start_up_stops_in_one_line(
    binary: Path, device: str, provider: str
) -> None:
    # The other half of the start-up failure: the provider is in the library, but CUDA (or
    # TensorRT) cannot start here. The one line must still name the provider.
    library = gpu_library()
    if library is None:
        pytest.skip("no onnxruntime-gpu library here (ORT_GPU_LIB, or target/gpu-wheel/site)")
    if shutil.which("nvidia-smi"):
        pytest.skip("this machine has a GPU: the provider may well start")
    result = subprocess.run(
        [str(binary), "--model", str(MODEL), "--listen", "127.0.0.1:0", "--no-metrics",
         "--device", device, "--ort-lib", str(library)],
        env={**os.environ, "RUST_LOG": "error"}, cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode != 0 and "panicked" not in result.stderr, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, f"not one line: {result.stderr!r}"
    assert provider in lines[0] and "could not start" in lines[0], lines[0]
