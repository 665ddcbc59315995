"""Zenoh settings: endpoint validation, config keys, session errors."""

import json
import socket

import pytest

from hw.session import (
    DEFAULT_ENDPOINT,
    SessionError,
    ZenohSettings,
    open_session,
    validate_endpoint,
)


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/127.0.0.1:7447",
        "tcp/localhost:7447",
        "tcp/[::1]:7447",
        "udp/10.0.0.2:7447",
        "tls/robot.lab.example:7447",
        "tcp/127.0.0.1:7447?prio=6-7",
        "tcp/127.0.0.1:7447#iface=lo",
        "unixsock-stream//tmp/sopra.sock",
    ],
)
def test_good_endpoints_are_accepted(endpoint: str) -> None:
    """Usual Zenoh endpoints pass validation unchanged."""
    assert validate_endpoint(endpoint) == endpoint


@pytest.mark.parametrize(
    "endpoint",
    [
        "",
        "127.0.0.1:7447",
        "tcp:127.0.0.1:7447",
        "tcp/127.0.0.1",
        "tcp/127.0.0.1:",
        "tcp/:7447",
        "tcp/127.0.0.1:70000",
        "tcp/127.0.0.1:0",
        "tcp/127.0.0.1:port",
        "tcp/::1:7447",
        "tcp/[::zz]:7447",
        "tcp/999.0.0.1:7447",
        "tcp/bad host:7447",
        "foo/bar:1",
        "TCP/127.0.0.1:7447",
    ],
)
def test_bad_endpoints_raise_clear_value_error(endpoint: str) -> None:
    """Malformed endpoints are refused, naming the endpoint."""
    with pytest.raises(ValueError, match="Zenoh endpoint"):
        validate_endpoint(endpoint)
    with pytest.raises(ValueError, match="Zenoh endpoint"):
        ZenohSettings(connect=(endpoint,))


def test_port_zero_only_for_listening() -> None:
    """Port 0 (any free port) makes sense for listen, not for connect."""
    ZenohSettings(listen=("tcp/127.0.0.1:0",))
    with pytest.raises(ValueError, match="out of range"):
        ZenohSettings(connect=("tcp/127.0.0.1:0",))


def test_settings_validation() -> None:
    """Bad mode, a bare string instead of a tuple, a non-bool are refused; lists become tuples."""
    with pytest.raises(ValueError, match="mode"):
        ZenohSettings(mode="server")
    with pytest.raises(ValueError, match="sequence"):
        ZenohSettings(listen=DEFAULT_ENDPOINT)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="multicast"):
        ZenohSettings(multicast_scouting=1)  # type: ignore[arg-type]
    s = ZenohSettings(connect=[DEFAULT_ENDPOINT])  # type: ignore[arg-type]
    assert s.connect == (DEFAULT_ENDPOINT,) and hash(s) == hash(ZenohSettings.bridge())


def test_defaults_match_design() -> None:
    """Server listens, bridges connect, on tcp/127.0.0.1:7447; peer mode; no multicast."""
    server, bridge = ZenohSettings.server(), ZenohSettings.bridge()
    assert server.listen == (DEFAULT_ENDPOINT,) and server.connect == ()
    assert bridge.connect == (DEFAULT_ENDPOINT,) and bridge.listen == ()
    for s in (server, bridge):
        assert s.mode == "peer" and not s.multicast_scouting


def test_config_carries_the_settings() -> None:
    """to_config writes mode, both endpoint lists and multicast scouting."""
    config = ZenohSettings(
        listen=("tcp/127.0.0.1:7450",), connect=("tcp/127.0.0.1:7451",)
    ).to_config()
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7450"]
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7451"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_busy_listen_port_raises_session_error() -> None:
    """Listening on a taken port fails with SessionError naming the endpoint."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        with pytest.raises(SessionError, match=endpoint.replace(".", r"\.")):
            open_session(ZenohSettings.server(endpoint))
