"""The shipped stubs are exactly what generate_stubs.py makes from proto/ today, and the package's
declared dependency floors match the versions the stubs check at import."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path
from types import ModuleType

import reward_client._proto as shipped
from helpers import REPO

CLIENT = REPO / "clients" / "python"


def load_generator() -> ModuleType:
    """generate_stubs.py as a module (it is a script, not part of the package)."""
    spec = importlib.util.spec_from_file_location("generate_stubs", CLIENT / "generate_stubs.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules["generate_stubs"] = module
    spec.loader.exec_module(module)
    return module


def test_shipped_stubs_match_a_fresh_generation_from_proto(tmp_path: Path) -> None:
    generator = load_generator()
    written = generator.generate(tmp_path, proto_root=REPO / "proto")
    source_dir = CLIENT / "src" / "reward_client" / "_proto"
    assert sorted(p.name for p in written) == sorted(generator.GENERATED)
    for path in written:
        fresh = path.read_bytes()
        assert fresh == (source_dir / path.name).read_bytes(), (
            f"{path.name} differs from proto/: "
            "run `.venv/bin/python clients/python/generate_stubs.py`"
        )
        # What is installed is what the repository ships.
        assert fresh == (Path(shipped.__file__).parent / path.name).read_bytes(), (
            f"installed {path.name} is stale: reinstall the package (make python-venv)"
        )


def test_a_changed_proto_is_detected(tmp_path: Path) -> None:
    generator = load_generator()
    proto_root = tmp_path / "proto"
    (proto_root / "reward" / "v1").mkdir(parents=True)
    text = (REPO / "proto" / "reward" / "v1" / "reward.proto").read_text()
    changed = text.replace("message InfoRequest {}", "message InfoRequest { bool verbose = 1; }")
    assert changed != text
    (proto_root / "reward" / "v1" / "reward.proto").write_text(changed)
    out = tmp_path / "out"
    generator.generate(out, proto_root=proto_root)
    shipped_pb2 = (CLIENT / "src" / "reward_client" / "_proto" / "reward_pb2.py").read_bytes()
    assert (out / "reward_pb2.py").read_bytes() != shipped_pb2


def test_dependency_floors_match_the_generated_code() -> None:
    source_dir = CLIENT / "src" / "reward_client" / "_proto"
    grpc_stub = (source_dir / "reward_pb2_grpc.py").read_text()
    pb2 = (source_dir / "reward_pb2.py").read_text()
    grpc_match = re.search(r"GRPC_GENERATED_VERSION = '([\d.]+)'", grpc_stub)
    protobuf_match = re.search(r"Protobuf Python Version: ([\d.]+)", pb2)
    assert grpc_match and protobuf_match, "the generated code names no versions"
    grpc_version, protobuf_version = grpc_match.group(1), protobuf_match.group(1)
    pyproject = (CLIENT / "pyproject.toml").read_text()
    assert f'"grpcio>={grpc_version}"' in pyproject
    assert f'"protobuf>={protobuf_version},<{int(protobuf_version.split(".")[0]) + 1}"' in pyproject
    pins = (CLIENT / "requirements-test.txt").read_text()
    assert f"grpcio-tools=={grpc_version}" in pins, "stubs were made by another grpcio-tools"


def test_stubs_have_every_rpc_of_the_proto() -> None:
    from reward_client._proto import reward_pb2_grpc

    proto = (REPO / "proto" / "reward" / "v1" / "reward.proto").read_text()
    rpcs = re.findall(r"^\s*rpc\s+(\w+)\s*\(", proto, flags=re.M)
    assert rpcs, "no rpc found in the proto"
    stub_source = Path(reward_pb2_grpc.__file__).read_text()
    for rpc in rpcs:
        assert f"'/reward.v1.RewardService/{rpc}'" in stub_source
