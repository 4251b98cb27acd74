"""The Stable-Baselines3 example is not run in CI (it needs torch), but it must stay valid Python
that uses only names the client exports."""

from __future__ import annotations

import ast
import py_compile

import reward_client
import reward_client.gym
from helpers import REPO

EXAMPLE = REPO / "clients" / "python" / "examples" / "sb3_clip_reward.py"


def test_sb3_example_compiles_and_uses_real_client_names(tmp_path) -> None:
    py_compile.compile(str(EXAMPLE), cfile=str(tmp_path / "example.pyc"), doraise=True)
    tree = ast.parse(EXAMPLE.read_text())
    assert ast.get_docstring(tree), "the example explains how to run it"
    modules = {"reward_client": reward_client, "reward_client.gym": reward_client.gym}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module in modules:
            for alias in node.names:
                assert hasattr(modules[node.module], alias.name), f"{node.module}.{alias.name}"
