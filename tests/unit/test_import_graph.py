"""The import graph of ``models/``, ``service/`` and ``clients/`` has no cycle (docs/contributing.md,
"Architecture"): every ``import`` and ``from ... import`` of the source, at module level and inside
functions alike (a lazy import only hides a cycle, it does not remove it), read with ``ast``. A cycle
fails the test, printed module by module."""

from __future__ import annotations

import pytest

from support_imports import PACKAGES, cycles, import_graph


@pytest.mark.parametrize(
    "packages",
    [
        pytest.param(("models",), id="models"),
        pytest.param(("service",), id="service"),
        pytest.param(("clients",), id="clients"),
        pytest.param(PACKAGES, id="all"),
    ],
)
def test_the_import_graph_has_no_cycle(packages):
    graph = import_graph(packages)
    assert len(graph) > 5, f"no modules found under {packages}"
    found = cycles(graph)
    assert not found, "import cycles:\n" + "\n".join("  " + " -> ".join(c) for c in found)


def test_the_cycle_finder_finds_a_cycle_and_only_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"d"}}
    assert cycles(graph) == [["a", "b", "c", "a"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
