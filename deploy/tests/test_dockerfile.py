"""The Dockerfile: hadolint finds nothing, every build input exists and passes the context's
ignore file, the runtime is non-root with a gRPC health check, and versions match the repo's.

No Docker engine runs here, so the image itself is not built; what can be checked without one is.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from stack import REPO, dockerfile_instructions, ignored_by

DOCKERFILE = REPO / "deploy" / "Dockerfile"
IGNORE = REPO / "deploy" / "Dockerfile.dockerignore"


def instructions() -> list[tuple[str, str]]:
    """The CPU Dockerfile's (INSTRUCTION, arguments) pairs."""
    return dockerfile_instructions(DOCKERFILE)


def ignored(path: str) -> bool:
    """Whether the CPU build context's ignore file excludes `path`."""
    return ignored_by(path, IGNORE)


def final_stage() -> list[tuple[str, str]]:
    """The instructions of the last stage (the runtime image)."""
    steps = instructions()
    start = max(i for i, (op, _) in enumerate(steps) if op == "FROM")
    return steps[start:]


def test_hadolint_finds_nothing() -> None:
    hadolint = shutil.which("hadolint") or str(Path(sys.executable).parent / "hadolint")
    result = subprocess.run(
        [hadolint, "--failure-threshold", "info", str(DOCKERFILE)], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_every_copied_path_exists_and_is_in_the_build_context() -> None:
    args = {
        a.split("=")[0].split()[-1]: a.split("=", 1)[1]
        for op, a in instructions()
        if op == "ARG" and "=" in a
    }
    copies = [a for op, a in instructions() if op == "COPY" and "--from=" not in a]
    assert copies
    for arguments in copies:
        *sources, _ = arguments.split()
        for source in sources:
            source = re.sub(r"\$\{(\w+)\}", lambda m: args[m.group(1)], source)
            assert (REPO / source).exists(), f"COPY {source}: no such path in the repository"
            assert not ignored(source), f"COPY {source}: excluded by {IGNORE.name}"
    for heavy in ("target", ".venv", "bench-models"):
        assert ignored(heavy), f"{heavy} would be sent to the build"


def test_cargo_manifest_inputs_are_copied() -> None:
    # Every target Cargo.toml declares must be in the build stage, or cargo refuses the manifest.
    copied = " ".join(a for op, a in instructions() if op == "COPY" and "--from=" not in a)
    manifest = (REPO / "Cargo.toml").read_text()
    for bench in re.findall(r'\[\[bench\]\]\s*name = "(\w+)"', manifest):
        assert (REPO / "benches" / f"{bench}.rs").exists()
    for needed in ("Cargo.toml", "Cargo.lock", "build.rs", "proto", "src", "benches"):
        assert needed in copied.split(), needed


def test_files_the_source_embeds_are_copied() -> None:
    # include_str!/include_bytes! read files at compile time: each must be in the build stage.
    copied = {a.split()[0] for op, a in instructions() if op == "COPY" and "--from=" not in a}
    embedded = set()
    for source in (REPO / "src").rglob("*.rs"):
        for relative in re.findall(r'include_(?:str|bytes)!\(\s*"([^"]+)"', source.read_text()):
            path = (source.parent / relative).resolve().relative_to(REPO)
            embedded.add(path)
            assert path.parts[0] in copied, f"{source.relative_to(REPO)} embeds {path}, not copied"
            assert not ignored(str(path)), f"{path} is excluded from the build context"
    assert embedded, "the source embeds the ImageNet templates at least"


def test_runtime_is_non_root_with_a_grpc_health_check(binary: Path) -> None:
    stage = final_stage()
    users = [a for op, a in stage if op == "USER"]
    assert users and users[-1].split(":")[0] not in ("0", "root")
    healthcheck = " ".join(a for op, a in stage if op == "HEALTHCHECK")
    command = json.loads(healthcheck.split("CMD", 1)[1])
    assert command[:2] == ["reward-server", "health"] and "127.0.0.1:50051" in command
    # The probe's flags are the binary's: it parses them (and answers --help) without a server.
    probe = subprocess.run([binary, *command[1:], "--help"], capture_output=True, text=True)
    assert probe.returncode == 0, probe.stderr
    # No Python in the runtime image: the health check is the server's own subcommand.
    base = next(a for op, a in stage if op == "FROM")
    assert "python" not in base and "pip" not in " ".join(a for op, a in stage if op == "RUN")
    assert [a for op, a in stage if op == "ENTRYPOINT"] == ['["reward-server"]']


def test_ports_and_env_match_the_manifests_and_the_server(binary: Path) -> None:
    stage = final_stage()
    exposed = {int(p) for op, a in stage if op == "EXPOSE" for p in a.split()}
    deployment = yaml.safe_load((REPO / "deploy" / "k8s" / "deployment.yaml").read_text())
    ports = {
        p["containerPort"] for p in deployment["spec"]["template"]["spec"]["containers"][0]["ports"]
    }
    assert exposed == ports
    env = " ".join(a for op, a in stage if op == "ENV")
    used = set(re.findall(r"\b(REWARD_\w+)=", env))
    help_text = subprocess.run(
        [binary, "--help"], capture_output=True, text=True, check=True
    ).stdout
    assert used and used <= set(re.findall(r"\[env: (\w+)=", help_text))
    assert "ORT_DYLIB_PATH=/opt/onnxruntime/lib/libonnxruntime.so.${ORT_VERSION}" in env


def test_versions_match_the_repository() -> None:
    args = {
        a.split("=")[0]: a.split("=", 1)[1] for op, a in instructions() if op == "ARG" and "=" in a
    }
    makefile = (REPO / "Makefile").read_text()
    assert re.search(rf"^ORT_VERSION \?= {re.escape(args['ORT_VERSION'])}$", makefile, flags=re.M)
    rust_version = re.search(
        r'^rust-version = "([\d.]+)"', (REPO / "Cargo.toml").read_text(), flags=re.M
    )
    assert rust_version and args["RUST_VERSION"] == rust_version.group(1)


def test_the_build_images_rust_compiles_every_locked_crate() -> None:
    # The image builds with rust:${RUST_VERSION}; a dependency that needs a newer rustc breaks it.
    cargo = shutil.which("cargo")
    if cargo is None:
        pytest.skip("cargo is not installed")
    args = {
        a.split("=")[0]: a.split("=", 1)[1] for op, a in instructions() if op == "ARG" and "=" in a
    }
    result = subprocess.run(
        [cargo, "metadata", "--format-version", "1", "--locked"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    )

    def version(v: str) -> tuple[int, ...]:
        return tuple(int(x) for x in v.split("."))

    needed = [
        (p["rust_version"], p["name"])
        for p in json.loads(result.stdout)["packages"]
        if p.get("rust_version")
    ]
    too_new = [(v, name) for v, name in needed if version(v) > version(args["RUST_VERSION"])]
    assert not too_new, f"rust:{args['RUST_VERSION']} is too old for {too_new}"


@pytest.mark.parametrize(
    "path",
    ["target/release/reward-server", ".venv/bin/python", "tools/export_clip.py", "clients/python"],
)
def test_the_context_leaves_out_what_the_image_does_not_need(path: str) -> None:
    assert ignored(path)
