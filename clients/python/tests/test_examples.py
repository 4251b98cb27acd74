"""The Stable-Baselines3 example is not run in CI (it needs torch), but it must stay valid Python
that uses only names the client exports (reward_client.sb3 is read, not imported: it needs SB3)."""

from __future__ import annotations

import ast
import py_compile
from pathlib import Path

import reward_client
import reward_client.gym
import reward_client.testing
from helpers import REPO

EXAMPLE = REPO / "clients" / "python" / "examples" / "sb3_clip_reward.py"


def test_sb3_example_compiles_and_uses_real_client_names(tmp_path: Path) -> None:
    py_compile.compile(str(EXAMPLE), cfile=str(tmp_path / "example.pyc"), doraise=True)
    tree = ast.parse(EXAMPLE.read_text())
    assert ast.get_docstring(tree), "the example explains how to run it"
    modules = {
        "reward_client": set(dir(reward_client)),
        "reward_client.gym": set(dir(reward_client.gym)),
        "reward_client.testing": set(dir(reward_client.testing)),
        "reward_client.sb3": sb3_exports(),
    }
    imported = set()
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.ImportFrom)
            and node.module
            and node.module.startswith("reward_client")
        ):
            assert node.module in modules, f"the example imports {node.module}"
            for alias in node.names:
                assert alias.name in modules[node.module], f"{node.module}.{alias.name}"
                imported.add(f"{node.module}.{alias.name}")
    assert "reward_client.sb3.make_clip_vec_env" in imported, (
        "the example batches with sb3's wrapper"
    )


def sb3_exports() -> set[str]:
    """The names in reward_client.sb3's __all__, read from its source."""
    tree = ast.parse(Path(reward_client.__file__).with_name("sb3.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets
        ):
            return set(ast.literal_eval(node.value))
    raise AssertionError("reward_client.sb3 has no __all__")
