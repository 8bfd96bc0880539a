"""A config file that names an endpoint twice (a hub rehearsed at 127.0.0.1) listens on it
once: zenoh would bind it twice and fail with "address in use"."""

from __future__ import annotations

from ppor.protocol.transport import ZenohTransport, free_port, listen_endpoints, make_config

QUIET = '"scouting": {"multicast": {"enabled": false}, "gossip": {"enabled": false}}'


def test_a_router_file_naming_an_endpoint_twice_listens_once(tmp_path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    path = tmp_path / "router.json5"
    path.write_text(f'{{"mode": "router", "listen": {{"endpoints": ["{ep}", "{ep}"]}}, {QUIET}}}')
    assert listen_endpoints(make_config(None, None, str(path), mode="router")) == [ep]
    hub = ZenohTransport.open(config_file=str(path), mode="router")  # failed before
    hub.close()
