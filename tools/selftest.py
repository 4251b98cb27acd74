"""The tools' own test runner: their tests need the tools' virtualenv (torch for some), not the CI
one, so they run as scripts (`tools/.venv/bin/python tools/test_export_fp16.py`) rather than under
pytest. `run(globals())` calls every `test_*` function, prints PASS, SKIP (`unittest.SkipTest`) or FAIL
for each and returns the exit status: 1 if any failed."""

from __future__ import annotations

import unittest
from typing import Any


def run(namespace: dict[str, Any]) -> int:
    """Runs every callable `test_*` in `namespace`, reporting every failure; 0 if all passed."""
    failed = 0
    for name, fn in list(namespace.items()):
        if name.startswith("test_") and callable(fn):
            try:
                fn()
                print(f"PASS {name}")
            except unittest.SkipTest as why:
                print(f"SKIP {name}: {why}")
            except Exception as err:  # noqa: BLE001 - report every failure, then exit non-zero
                failed += 1
                print(f"FAIL {name}: {type(err).__name__}: {err}")
    return 1 if failed else 0
