"""Zenoh's shared memory is off in every config we build (`common.transport.SHARED_MEMORY`),
unless a Zenoh config file given to us sets it: then the file decides."""

from __future__ import annotations

import json

import pytest

from common.transport import SHARED_MEMORY, zenoh_client_config, zenoh_peer_config, zenoh_router_config


def _shm(config) -> bool:
    return json.loads(config.get_json("transport/shared_memory/enabled"))


@pytest.mark.parametrize("build", [
    lambda f: zenoh_client_config(["tcp/127.0.0.1:7447"], config_file=f),
    lambda f: zenoh_router_config(["tcp/127.0.0.1:7447"], config_file=f),
])
def test_shared_memory_is_off_unless_the_config_file_sets_it(tmp_path, build):
    assert SHARED_MEMORY is False
    assert _shm(build(None)) is False
    silent = tmp_path / "silent.json5"
    silent.write_text('{ scouting: { multicast: { enabled: false } } }\n')
    assert _shm(build(str(silent))) is False
    on = tmp_path / "on.json5"
    on.write_text('{ transport: { shared_memory: { enabled: true } } }\n')
    assert _shm(build(str(on))) is True


def test_a_peer_has_shared_memory_off():
    assert _shm(zenoh_peer_config(["tcp/127.0.0.1:7447"])) is False
