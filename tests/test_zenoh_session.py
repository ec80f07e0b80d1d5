"""Real Zenoh sessions on 127.0.0.1: two peers, one listening, one connecting."""

from __future__ import annotations

import socket
import threading

import pytest

from companion import messages as m
from companion.zenoh_session import ZenohConfigError, ZenohOptions, build_config, open_session


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_two_peers_on_loopback_exchange_a_track():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    got: list[m.ConvoyTrackMsg] = []
    ev = threading.Event()
    with open_session(ZenohOptions(mode="peer", listen=(ep,))) as a, open_session(
        ZenohOptions(mode="peer", connect=(ep,))
    ) as b:

        def on(sample) -> None:
            got.append(m.decode_track(sample.payload.to_bytes()))
            ev.set()

        b.declare_subscriber(m.key_track("t1"), on)
        msg = m.ConvoyTrackMsg(1, 1.0, (m.TrackPoint(1.0, 2.0, 3.0),))
        for _ in range(50):  # the link takes a moment to come up
            a.put(m.key_track("t1"), m.encode_track(msg))
            if ev.wait(0.1):
                break
    assert got and got[0] == msg


@pytest.mark.parametrize(
    ("opts", "msg"),
    [
        (ZenohOptions(connect=("127.0.0.1:7447",)), "not of the form"),
        (ZenohOptions(mode="router2"), "must be 'peer' or 'client'"),
        (ZenohOptions(config_file="/nonexistent/z.json5"), "does not exist"),
    ],
)
def test_bad_zenoh_options(opts, msg):
    with pytest.raises(ZenohConfigError, match=msg):
        build_config(opts)


def test_bad_config_file(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{ mode: 12, ")
    with pytest.raises(ZenohConfigError, match=r"z\.json5"):
        build_config(ZenohOptions(config_file=str(f)))
