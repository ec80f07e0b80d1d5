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


def _listening_ports() -> set[str]:
    """Local addresses of the TCP sockets in LISTEN state that this process holds."""
    import os

    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            link = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = set()
    for table in ("/proc/self/net/tcp", "/proc/self/net/tcp6"):
        with open(table) as fh:
            for line in fh.readlines()[1:]:
                f = line.split()
                if f[3] == "0A" and f[9] in inodes:  # 0A: TCP_LISTEN
                    out.add(f[1])
    return out


@pytest.mark.parametrize("config_file", [None, "companion/deploy/zenoh.json5"])
def test_a_session_listens_nowhere_unless_told(config_file):
    """zenoh's default peer listens on tcp/[::]:0, a port on every interface of the board;
    neither our defaults nor the installed companion config may do that."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cfg = str(root / config_file) if config_file else None
    before = _listening_ports()
    with open_session(ZenohOptions(config_file=cfg)):
        assert _listening_ports() - before == set()
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohOptions(config_file=cfg, listen=(ep,))):
        new = _listening_ports() - before
        assert len(new) == 1 and next(iter(new)).startswith("0100007F:")  # 127.0.0.1 only
