"""`gssc describe` as a new user tries it: a model directory or a model of the bundled ``models/zoo`` just
works (the card read, its hashes verified), and each architecture says what it is (refiner, base)."""

from __future__ import annotations

import json

import pytest

from clients.cli import main
from models.checkpoints import ModelCard
from models.deployment import ZOO_DIR

ZOO_MODEL = "s2d2-small-ps3-v2"


@pytest.mark.parametrize("given", [str(ZOO_DIR / ZOO_MODEL), ZOO_MODEL], ids=["directory", "zoo name"])
def test_describe_takes_a_model_directory_or_a_zoo_name(capsys, given):
    card = ModelCard.read(ZOO_DIR / ZOO_MODEL)
    assert main(["describe", given, "--json", "--no-flops"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["name"] == ZOO_MODEL and report["kind"] == "refiner"
    assert report["model_card"]["files_verified"] and report["model_card"]["files"] == card.files
    assert report["parameters"] == card.parameter_count  # the weights the card describes, counted again


@pytest.mark.parametrize("given", ["lmscnet", "lmscnet-ps3-v2"], ids=["architecture", "zoo name"])
def test_describe_calls_a_base_a_base(capsys, given):
    assert main(["describe", given, "--json", "--no-flops"]) == 0
    assert json.loads(capsys.readouterr().out)["kind"] == "base"


def test_describe_of_an_unknown_name_lists_the_zoo(capsys):
    assert main(["describe", "s2d2-smal-ps3-v2"]) == 2
    err = capsys.readouterr().err
    assert "unknown model 's2d2-smal-ps3-v2'" in err and ZOO_MODEL in err and "s2d2-small" in err


@pytest.mark.parametrize("server", ["ftp://127.0.0.1:8000", "127.0.0.1:http", "http://"])
def test_bench_refuses_an_address_no_http_request_can_reach_at_once(capsys, server):
    """Not 120 s of "not ready": exit 2 with the reason, before any request."""
    import time

    started = time.monotonic()
    assert main(["bench", "--server", server, "--requests", "1"]) == 2
    assert time.monotonic() - started < 10
    err = capsys.readouterr().err
    assert f"server {server!r}" in err and "HOST:PORT" in err
