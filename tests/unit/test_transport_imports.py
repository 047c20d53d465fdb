"""No transport imports another (docs/contributing.md, "Architecture"; KServe's REST and gRPC frontends
both hold the DataPlane and neither imports the other): the REST routes, the Open Inference Protocol
routes, the health routes and the gRPC servicer import the core (``service.dataplane``) and what it
rests on, never one another, directly or through any module of ours in between. Imports are read
with ``ast`` (module level and inside functions), as tests/unit/test_import_graph.py reads them (tests/support_imports.py)."""

from __future__ import annotations

import pytest

from support_imports import import_graph

TRANSPORTS = ("service.routes.v1", "service.routes.oip", "service.routes.health", "service.grpc_server")
CORE = "service.dataplane"


def reachable(graph: dict[str, set[str]], start: str) -> dict[str, list[str]]:
    """Every module ``start`` imports, directly or not, with one import path to it."""
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        node = frontier.pop()
        for nxt in sorted(graph.get(node, ())):
            if nxt not in paths:
                paths[nxt] = paths[node] + [nxt]
                frontier.append(nxt)
    return paths


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph(("models", "service"))


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_a_transport_imports_no_other_transport(graph, transport):
    assert transport in graph, f"{transport} is not a module of service/"
    paths = reachable(graph, transport)
    crossed = [" -> ".join(paths[other]) for other in TRANSPORTS if other != transport and other in paths]
    assert not crossed, f"{transport} imports another transport:\n" + "\n".join(crossed)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_a_transport_holds_the_core(graph, transport):
    assert CORE in reachable(graph, transport), f"{transport} does not reach {CORE}"


def test_the_core_imports_no_transport(graph):
    paths = reachable(graph, CORE)
    assert not [t for t in TRANSPORTS if t in paths], [" -> ".join(paths[t]) for t in TRANSPORTS if t in paths]
