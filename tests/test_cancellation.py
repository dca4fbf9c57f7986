"""Tasks end when they are cancelled: the package never uses ``asyncio.wait_for``.

On Python 3.11 ``wait_for`` loses a cancel that arrives in the same loop turn as its awaitable's
result: it returns the result, and a loop around it runs on. The video reader of the drone link
was such a loop (a read completes at every packet), and a ``stop()`` waiting for it hung until the
test's own timeout. ``asyncio.timeout`` keeps the cancel; it is the one way to bound an await here.
"""

from __future__ import annotations

import ast

from tests.test_imports import _modules


def _wait_for_calls() -> list[str]:
    found = []
    for name, path in _modules().items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Attribute) and node.attr == "wait_for" and isinstance(node.value, ast.Name) \
                    and node.value.id == "asyncio":
                found.append(f"{name}:{node.lineno}")
    return found


def test_no_module_bounds_an_await_with_wait_for():
    assert _wait_for_calls() == []

