"""Regenerates the gRPC stubs that reward_client ships, from the repository's proto/ directory.

The package ships generated code (so `pip install clients/python` needs no code generator and no
proto files), and this script is the only way that code is made: the test suite runs it into a
temporary directory and compares the result with the shipped files byte for byte, so the stubs
cannot drift from proto/. Run it after editing the proto:

    .venv/bin/python clients/python/generate_stubs.py

It needs grpcio-tools (pinned in requirements-test.txt), whose bundled protoc decides the output.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTO_ROOT = HERE.parent.parent / "proto"
PROTO_FILE = "reward/v1/reward.proto"
PACKAGE_DIR = HERE / "src" / "reward_client" / "_proto"
GENERATED = ("reward_pb2.py", "reward_pb2.pyi", "reward_pb2_grpc.py")
# protoc writes an absolute import of the proto's own module path; inside the package it is a
# sibling.
ABSOLUTE_IMPORT = "from reward.v1 import reward_pb2 as"
RELATIVE_IMPORT = "from . import reward_pb2 as"


def generate(out_dir: Path, proto_root: Path = PROTO_ROOT) -> list[Path]:
    """Writes the stub files for proto_root/reward/v1/reward.proto into out_dir; returns their
    paths."""
    from grpc_tools import protoc  # imported here: only this script and its test need grpcio-tools

    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "protoc",
            f"-I{proto_root}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            PROTO_FILE,
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"protoc failed on {proto_root / PROTO_FILE}")
        written = []
        for name in GENERATED:
            text = (Path(tmp) / "reward" / "v1" / name).read_text(encoding="utf-8")
            text = text.replace(ABSOLUTE_IMPORT, RELATIVE_IMPORT)
            target = out_dir / name
            target.write_text(text, encoding="utf-8")
            written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    """Command line: regenerate into the package (default) or into --out."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=PACKAGE_DIR, help="output directory")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
