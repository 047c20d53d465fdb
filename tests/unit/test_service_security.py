"""The default ``Host`` policy for each kind of bind address, and the parsing of ``Host`` values and of
the ``allowed_hosts`` / ``cors_origins`` settings (the real-process checks are in
tests/e2e/test_service_closed_default.py; test servers bind 127.0.0.1 only, so the other binds are
checked here)."""

from __future__ import annotations

import socket

import pytest

from service.security import HostPolicy, host_name, is_loopback_bind
from service.settings import ServiceSettings

FOREIGN = ["attacker.example", "attacker.example:8000", "localhost.attacker.example", "127.0.0.1.nip.io"]


@pytest.mark.parametrize("bind", ["127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost", "LOCALHOST"])
def test_a_loopback_bind_answers_only_the_loopback_names(bind):
    assert is_loopback_bind(bind)
    policy = HostPolicy.from_settings(ServiceSettings(host=bind))
    for host in ["localhost", "localhost:8000", "127.0.0.1:1", "[::1]:8000", "[::1]"]:
        assert policy.allows(host), host
    for host in FOREIGN + ["10.0.0.5:8000", socket.gethostname(), None, ""]:
        assert not policy.allows(host), host


@pytest.mark.parametrize("bind", ["0.0.0.0", "::"])
def test_a_wildcard_bind_adds_ip_addresses_and_the_machine_name(bind):
    assert not is_loopback_bind(bind)
    policy = HostPolicy.from_settings(ServiceSettings(host=bind))
    for host in ["localhost:8000", "10.0.0.5:8000", "[fd00::5]:8000", "192.168.1.20", socket.gethostname()]:
        assert policy.allows(host), host  # a rebinding page sends its own domain name, never an IP address
    for host in FOREIGN + ["gssc-serve", "gssc-serve.default.svc.cluster.local"]:
        assert not policy.allows(host), host


@pytest.mark.parametrize(
    "bind,address", [("10.1.2.3", "10.1.2.3:8000"), ("fd00::7", "[fd00::7]:8000"), ("gssc.internal", "gssc.internal")]
)
def test_a_specific_bind_adds_its_address_only(bind, address):
    policy = HostPolicy.from_settings(ServiceSettings(host=bind))
    assert policy.allows(address) and policy.allows("127.0.0.1:8000")
    for host in FOREIGN + ["10.1.2.4:8000", "[fd00::8]"]:
        assert not policy.allows(host), host


def test_allowed_hosts_replaces_the_default_and_keeps_the_loopback_names():
    policy = HostPolicy.from_settings(
        ServiceSettings(host="0.0.0.0", allowed_hosts="GSSC.example.com, *.svc.cluster.local,::1")
    )
    for host in ["gssc.example.com:443", "a.b.svc.cluster.local", "[::1]:80", "localhost", "127.0.0.1"]:
        assert policy.allows(host), host
    for host in FOREIGN + ["10.0.0.5", "svc.cluster.local", "gssc.example.com.attacker.example"]:
        assert not policy.allows(host), host
    assert HostPolicy.from_settings(ServiceSettings(allowed_hosts="*")).allows("anything.example:1")
    assert HostPolicy.from_settings(ServiceSettings(allowed_hosts=["a.example", "b.example"])).allows("b.example")


@pytest.mark.parametrize(
    "value,name",
    [
        ("Example.COM:80", "example.com"),
        ("example.com.", "example.com"),
        ("[::1]:8000", "::1"),
        ("[::1]", "::1"),
        ("::1", None),
        ("[::1", None),
        ("a:b", None),
        ("host:80x", None),
        ("", None),
    ],
)
def test_host_header_values(value, name):
    assert host_name(value) == name


def test_settings_reject_what_is_not_a_host_or_an_origin():
    with pytest.raises(ValueError, match="is not a host name"):
        ServiceSettings(allowed_hosts="https://gssc.example.com/")
    with pytest.raises(ValueError, match="is not an origin"):
        ServiceSettings(cors_origins="app.example.com")
    with pytest.raises(ValueError, match="is not an origin"):
        ServiceSettings(cors_origins="https://app.example.com/path")
    assert ServiceSettings(cors_origins="https://app.example.com/, http://localhost:3000").cors_origins == (
        "https://app.example.com",
        "http://localhost:3000",
    )
    assert ServiceSettings(allowed_hosts="").allowed_hosts is None and ServiceSettings().cors_origins == ()
