"""The Dockerfile: hadolint finds nothing, every build input exists and passes the context's
ignore file, the runtime is non-root with a gRPC health check, and versions match the repo's.
Its OpenVINO flavour (build args ORT_PACKAGE=onnxruntime-openvino, ORT_VERSION=1.24.1) is checked
statically, and both flavours' library layouts are rebuilt from the wheels installed here and
served from, with nothing but the image's environment.

No Docker engine runs here, so the image itself is not built; what can be checked without one is.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from reward_client import RewardClient
from reward_client.testing import wait_for
from stack import REPO, dockerfile_instructions, ignored_by, makefile_variable, wheel_library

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


# ---------------------------------------------------------------------------------------------
# The OpenVINO flavour: the same Dockerfile, the library from another wheel

# Each flavour: its build args (none: the defaults), the virtualenv holding its wheel here, the
# Makefile variable its ORT_VERSION must equal, and the `-e` settings it runs with.
FLAVOURS = {
    "cpu": {"venv": ".venv", "version": "ORT_VERSION", "package": "onnxruntime"},
    "openvino": {"venv": ".venv-openvino", "version": "OPENVINO_VERSION",
                 "package": "onnxruntime-openvino"},
}


def stage(name: str) -> list[tuple[str, str]]:
    """The instructions of the stage `FROM ... AS name`."""
    stages: list[list[tuple[str, str]]] = []
    for op, args in instructions():
        if op == "FROM":
            stages.append([])
        if stages:
            stages[-1].append((op, args))
    (found,) = [s for s in stages if s[0][1].endswith(f" AS {name}")]
    return found


def global_args() -> dict[str, str]:
    """The ARG defaults declared before the first FROM."""
    args = {}
    for op, a in instructions():
        if op == "FROM":
            break
        if op == "ARG" and "=" in a:
            args[a.split("=", 1)[0]] = a.split("=", 1)[1]
    return args


def header_commands() -> list[list[str]]:
    """The `docker ...` commands of the Dockerfile's header comment, as argument lists."""
    commands = []
    for line in DOCKERFILE.read_text().splitlines():
        if not line.startswith("#"):
            break
        text = line.lstrip("#").strip()
        if text.startswith("docker "):
            commands.append(shlex.split(text))
    return commands


def documented(flavour: str) -> tuple[list[str], list[str]]:
    """The header's `docker build` and `docker run` commands for a flavour (the OpenVINO ones are
    the commands that name the onnxruntime-openvino wheel and its tag)."""
    builds = [c for c in header_commands() if c[1] == "build"]
    runs = [c for c in header_commands() if c[1] == "run"]
    if flavour == "cpu":
        return builds[0], runs[0]
    (build,) = [c for c in builds if f"ORT_PACKAGE={FLAVOURS[flavour]['package']}" in c]
    tag = build[build.index("-t") + 1]
    (run,) = [c for c in runs if tag in c]
    return build, run


def build_args(command: list[str]) -> dict[str, str]:
    """The --build-arg NAME=VALUE pairs of a `docker build` command."""
    return dict(command[i + 1].split("=", 1) for i, a in enumerate(command) if a == "--build-arg")


def run_env(command: list[str]) -> dict[str, str]:
    """The -e NAME=VALUE pairs of a `docker run` command."""
    return dict(command[i + 1].split("=", 1) for i, a in enumerate(command) if a == "-e")


def image_env(ort_version: str) -> dict[str, str]:
    """The runtime stage's ENV, with ${ORT_VERSION} as the flavour's."""
    text = " ".join(a for op, a in final_stage() if op == "ENV")
    pairs = dict(re.findall(r"\b(\w+)=(\S+)", text))
    return {k: v.replace("${ORT_VERSION}", ort_version) for k, v in pairs.items()}


def test_the_wheel_is_a_build_arg_and_its_libraries_are_copied_whole() -> None:
    args = global_args()
    assert args["ORT_PACKAGE"] == "onnxruntime", "the default image is the CPU wheel's"
    ort = stage("onnxruntime")
    assert {"ARG ORT_PACKAGE", "ARG ORT_VERSION"} <= {f"{op} {a}" for op, a in ort}
    (install,) = [a for op, a in ort if op == "RUN"]
    assert '"${ORT_PACKAGE}==${ORT_VERSION}"' in install and "--no-deps" in install
    # The library ORT_DYLIB_PATH names must be in the wheel (a package and version that do not
    # match stop the build, not the container), and every lib*.so* of its folder is copied: the
    # OpenVINO provider, OpenVINO, its plugins and TBB find each other through RPATH $ORIGIN.
    assert 'test -f "/wheel/onnxruntime/capi/libonnxruntime.so.${ORT_VERSION}"' in install
    assert re.search(r"\bcp /wheel/onnxruntime/capi/lib\*\.so\* /out/", install), install
    assert ("COPY", "--from=onnxruntime /out/ /opt/onnxruntime/lib/") in final_stage()
    assert image_env("X")["ORT_DYLIB_PATH"] == "/opt/onnxruntime/lib/libonnxruntime.so.X"


def test_the_header_documents_the_openvino_build_and_run() -> None:
    build, run = documented("openvino")
    assert build[:4] == ["docker", "build", "-f", "deploy/Dockerfile"] and build[-1] == "."
    values = build_args(build)
    assert set(values) <= set(global_args()), "every --build-arg is one of the Dockerfile's ARGs"
    assert values == {"ORT_PACKAGE": "onnxruntime-openvino",
                      "ORT_VERSION": makefile_variable("OPENVINO_VERSION")}
    version = re.search(r'^version = "([^"]+)"', (REPO / "Cargo.toml").read_text(), re.M)
    assert version
    tag = build[build.index("-t") + 1]
    assert tag == f"reward-server:{version.group(1)}-openvino"
    # The tag deploy/components/openvino runs.
    component = yaml.safe_load(
        (REPO / "deploy" / "components" / "openvino" / "kustomization.yaml").read_text())
    assert [f"reward-server:{i['newTag']}" for i in component["images"]] == [tag]
    assert run[:2] == ["docker", "run"] and run[-1] == tag
    # No device or precision: the server's default, auto, finds OpenVINO in the image's library
    # and picks the precision from the CPU.
    assert run_env(run) == {}


def test_the_device_is_chosen_at_run_time_not_baked_in(binary: Path) -> None:
    # The same Dockerfile serves on the CPU provider or OpenVINO: the server's default, auto,
    # picks from the library each flavour copies in (an explicit REWARD_DEVICE from `docker run
    # -e` or a Kubernetes component wins), never a device from the Dockerfile.
    settings = " ".join(a for op, a in instructions() if op in ("ENV", "ARG"))
    assert "REWARD_DEVICE" not in settings and "REWARD_OPENVINO_PRECISION" not in settings
    assert server_default(binary, "device") == "auto"


def server_default(binary: Path, flag: str) -> str:
    """The `[default: ...]` that `reward-server --help` shows for --flag."""
    help_text = subprocess.run([binary, "--help"], capture_output=True, text=True, check=True).stdout
    section = help_text.split(f"--{flag} <", 1)[1].split("\n      --", 1)[0]
    match = re.search(r"\[default: ([^\]]+)\]", section)
    assert match, section
    return match.group(1)


def provider_reason(log: str) -> str:
    """The reason on the server's `execution provider` start-log line (what Info.device_reason
    reports): `auto: ...` when auto chose."""
    lines = [line for line in log.splitlines() if "execution provider" in line and "reason=" in line]
    assert lines, log[-4000:]
    return lines[-1].split("reason=", 1)[1].strip()


def cpu_has_bf16() -> bool:
    """Whether this CPU has bf16 in hardware (AMX or AVX-512 BF16), as auto reads it."""
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    flags = {f for line in cpuinfo.splitlines() if line.startswith("flags") for f in line.split()}
    return bool({"amx_bf16", "avx512_bf16"} & flags)


def image_libraries(capi: Path, out: Path) -> list[Path]:
    """What the onnxruntime stage's cp puts in /out, taken from the wheel's capi folder `capi`
    into `out` (the pattern is the Dockerfile's own)."""
    (install,) = [a for op, a in stage("onnxruntime") if op == "RUN"]
    match = re.search(r"\bcp /wheel/onnxruntime/capi/(\S+) /out/", install)
    assert match, install
    out.mkdir()
    copied = []
    for path in sorted(capi.glob(match.group(1))):
        shutil.copy2(path, out / path.name)
        copied.append(out / path.name)
    return copied


def flavour_library(flavour: str) -> Path:
    """The flavour's libonnxruntime.so in its virtualenv here; skips when there is none."""
    venv = FLAVOURS[flavour]["venv"]
    library = wheel_library(Path(venv))
    if library is None:
        pytest.skip(f"no {FLAVOURS[flavour]['package']} wheel in {venv} "
                    f"(`make {'openvino-venv' if flavour == 'openvino' else 'venv'}`; `make test` "
                    "installs it)")
    version = makefile_variable(FLAVOURS[flavour]["version"])
    assert library.name == f"libonnxruntime.so.{version}", (
        f"{library} is not the Makefile's {FLAVOURS[flavour]['version']} {version}: rebuild {venv}")
    return library


def start_image_like(binary: Path, lib_dir: Path, ort_version: str, run: dict[str, str],
                     cwd: Path) -> tuple[subprocess.Popen[str], dict[str, str]]:
    """The server as the image starts it: only the image's ENV (its library folder at lib_dir,
    the baked-in model from the repository, listeners on free loopback ports) and `run` (the
    `docker run -e` settings), no ORT_DYLIB_PATH or LD_LIBRARY_PATH of this machine's, run
    outside the repository (so no ./.venv to fall back on)."""
    values = image_env(ort_version)
    model = re.search(r"^ARG MODEL=(\S+)$", DOCKERFILE.read_text(), flags=re.M)
    assert model and values["REWARD_MODEL"] == "/models/model"
    values["REWARD_MODEL"] = str(REPO / model.group(1))
    values["ORT_DYLIB_PATH"] = values["ORT_DYLIB_PATH"].replace(
        "/opt/onnxruntime/lib", str(lib_dir))
    # Port 0, and the bound address read from the server's first line: a port picked here and
    # passed on could be taken by another process before the server binds it.
    values["REWARD_LISTEN"] = "127.0.0.1:0"
    values["REWARD_METRICS_LISTEN"] = "127.0.0.1:0"
    values.update(run)
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), **values}
    out = cwd / "server.out"
    process = subprocess.Popen(
        [str(binary)], env=env, cwd=cwd, stdin=subprocess.DEVNULL, stdout=open(out, "w"),
        stderr=open(cwd / "server.log", "w"), text=True,
    )

    def listening() -> bool:
        found = re.search(r"^reward-server listening on (\S+)$", out.read_text(), flags=re.M)
        if found:
            values["REWARD_LISTEN"] = found.group(1)
        return bool(found) or process.poll() is not None

    wait_for(listening, 120.0, interval=0.1)
    return process, values


def healthy(binary: Path, address: str, process: subprocess.Popen[str], log: Path) -> bool:
    """The image's HEALTHCHECK command, pointed at `address`: SERVING (raises with the server's
    log when it has exited)."""
    healthcheck = " ".join(a for op, a in final_stage() if op == "HEALTHCHECK")
    command = json.loads(healthcheck.split("CMD", 1)[1])
    command[command.index("--server") + 1] = address
    if process.poll() is not None:
        raise AssertionError(f"the server exited {process.returncode}:\n{log.read_text()[-4000:]}")
    result = subprocess.run([str(binary), *command[1:]], capture_output=True, text=True)
    return result.returncode == 0 and result.stdout.strip() == "SERVING"


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_each_flavours_library_layout_serves_with_only_the_images_environment(
    binary: Path, tmp_path: Path, flavour: str
) -> None:
    library = flavour_library(flavour)
    build, run = documented(flavour)
    ort_version = build_args(build).get("ORT_VERSION", global_args()["ORT_VERSION"])
    lib_dir = tmp_path / "opt-onnxruntime-lib"
    copied = image_libraries(library.parent, lib_dir)
    assert lib_dir / library.name in copied
    process, values = start_image_like(binary, lib_dir, ort_version, run_env(run), tmp_path)
    log = tmp_path / "server.log"
    try:
        # Within the HEALTHCHECK's start period.
        start = re.search(r"--start-period=(\d+)s",
                          " ".join(a for op, a in final_stage() if op == "HEALTHCHECK"))
        assert start
        began = time.monotonic()
        assert wait_for(lambda: healthy(binary, values["REWARD_LISTEN"], process, log),
                        float(start.group(1)), interval=0.2), log.read_text()[-4000:]
        ready = time.monotonic() - began
        with RewardClient(values["REWARD_LISTEN"]) as client:
            info = client.info()
        assert info.device == ("openvino:CPU" if flavour == "openvino" else "cpu"), info.device
        # auto chose it, and its start log says why.
        reason = provider_reason(log.read_text())
        assert reason.startswith("auto: "), reason
        # Every ONNX Runtime, OpenVINO and TBB library the process mapped is from the image's
        # folder: they found each other there, not anywhere on this machine.
        maps = Path(f"/proc/{process.pid}/maps").read_text().split()
        mapped = {Path(p) for p in maps
                  if re.match(r"lib(onnxruntime|openvino|tbb)", Path(p).name)}
        assert lib_dir / library.name in mapped
        assert {p.parent for p in mapped} == {lib_dir}, sorted(mapped)
        if flavour == "openvino":
            assert lib_dir / "libopenvino_intel_cpu_plugin.so" in mapped
            # bf16 where this CPU has it in hardware, else fp32 (OpenVINO's CPU default).
            precision = "in bf16" if cpu_has_bf16() else "in fp32"
            assert reason.endswith(precision), reason
            assert ("inference=bf16" in log.read_text()) == cpu_has_bf16()
        print(f"{flavour}: SERVING after {ready:.2f}s, {len(copied)} libraries")
    finally:
        process.terminate()
        process.wait(20)


# What the runtime base (debian:bookworm-slim) has of the libraries the wheels' libraries link:
# glibc's, libgcc-s1 and libstdc++6 (apt needs them) and zlib1g (dpkg does).
RUNTIME_BASE_LIBRARIES = {
    "ld-linux-x86-64.so.2", "libc.so.6", "libm.so.6", "libdl.so.2", "libpthread.so.0",
    "librt.so.1", "libgcc_s.so.1", "libstdc++.so.6", "libz.so.1",
}
# Linked by a library the image does not serve with: OpenVINO's GPU plugin needs an OpenCL ICD
# (and an Intel GPU), so `--device openvino:GPU` is not for this image.
NOT_IN_THE_IMAGE = {"libopenvino_intel_gpu_plugin.so": {"libOpenCL.so.1"}}


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_the_runtime_base_has_every_library_the_copied_ones_link(
    flavour: str, tmp_path: Path
) -> None:
    readelf = shutil.which("readelf")
    if readelf is None:
        pytest.skip("readelf is not installed (binutils)")
    copied = image_libraries(flavour_library(flavour).parent, tmp_path / "lib")
    names = {p.name for p in copied}
    for path in copied:
        dynamic = subprocess.run([readelf, "-d", str(path)], capture_output=True, text=True,
                                 check=True).stdout
        needed = set(re.findall(r"\(NEEDED\)\s+Shared library: \[([^\]]+)\]", dynamic))
        missing = needed - names - RUNTIME_BASE_LIBRARIES - NOT_IN_THE_IMAGE.get(path.name, set())
        assert not missing, f"{path.name} links {sorted(missing)}: not in the wheel or the base"


def test_the_openvino_provider_needs_more_than_libonnxruntime(
    binary: Path, tmp_path: Path
) -> None:
    # Why the whole folder is copied: with libonnxruntime.so alone (what the CPU image once
    # took), an explicit `--device openvino` stops start-up naming the provider.
    library = flavour_library("openvino")
    lib_dir = tmp_path / "only-libonnxruntime"
    lib_dir.mkdir()
    shutil.copy2(library, lib_dir / library.name)
    build, run = documented("openvino")
    process, _ = start_image_like(binary, lib_dir, build_args(build)["ORT_VERSION"],
                                  {**run_env(run), "REWARD_DEVICE": "openvino",
                                   "RUST_LOG": "error"}, tmp_path)
    try:
        assert process.wait(60) != 0
    finally:
        if process.poll() is None:
            process.kill()
    lines = [line for line in (tmp_path / "server.log").read_text().splitlines() if line.strip()]
    assert "OpenVINOExecutionProvider" in lines[-1] and "could not start" in lines[-1], lines
