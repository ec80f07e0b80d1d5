"""Zenoh over TLS (companion/deploy/zenoh-tls-*.json5) on real Zenoh sessions on 127.0.0.1,
with certificates made at test time by the openssl commands of docs/security.md.

- The GCS's real track publisher (publish_loop) reaches the companion's real ZenohLink
  through a TLS router, with mTLS and with server-only TLS.
- With mTLS, a client without a certificate or with one from another CA cannot open a
  session (client mode) or receives nothing (peer mode) while the certified one receives.
- The companion refuses a router whose certificate is from another CA, or does not name the
  address it connects to (verify_name_on_connect off lets that one through: the control).
- Access control by certificate Common Name: only CN "gcs" may publish the track and only
  CN "uav1" uav1's plan; without the access control the rogue's track IS delivered.
- The edge check (companion.zenoh_tls, run by build_config before zenoh.open): every
  rejection path, and the message reaching preflight and `relay-gcs convoy`.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from companion import messages as m
from companion.clock import ManualClock
from companion.zenoh_link import ZenohLink
from companion.zenoh_session import (
    ZenohConfigError,
    ZenohOpenError,
    ZenohOptions,
    build_config,
    open_session,
)
from gcs_bridge.convoy import TrackConfig, publish_loop
from gcs_bridge.routes import Route
from gcs_bridge.sources.route_player import RoutePlayer
from tests.deploy_support import free_port, ground_services, wait_for, zone_set
from tests.tls_certs import Pki, have_openssl, issue, make_ca

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "companion" / "deploy"
RELAY_GCS = [sys.executable, "-c", "import sys; from gcs_bridge.cli import main; sys.exit(main())"]
TLS = "transport/link/tls/"
MISSION = "demo"

pytestmark = pytest.mark.skipif(not have_openssl(), reason="no openssl CLI to make certificates")


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> tuple[Pki, Pki]:
    """The mission CA (router, gcs, uav1, uav2, rogue, a router cert with only a DNS name)
    and another CA (a "gcs" client certificate and a "router" server certificate)."""
    base = tmp_path_factory.mktemp("tls")
    ours = make_ca(base / "ours")
    issue(ours, "router", server=True)
    issue(ours, "dnsonly", ext="subjectAltName=DNS:localhost\nextendedKeyUsage=serverAuth\n")
    for name in ("gcs", "uav1", "uav2", "rogue"):
        issue(ours, name)
    other = make_ca(base / "other", cn="some other CA")
    issue(other, "gcs")
    issue(other, "router", server=True)
    return ours, other


def _router(port: int, pki: Pki, *, mtls: bool = True, acl: bool = True,
            server: str = "router") -> ZenohOptions:
    return ZenohOptions(config_file=str(DEPLOY / "zenoh-tls-router.json5"), extra={
        "listen/endpoints": [f"tls/127.0.0.1:{port}"],
        TLS + "root_ca_certificate": pki.ca,
        TLS + "listen_certificate": pki.cert(server),
        TLS + "listen_private_key": pki.key(server),
        TLS + "enable_mtls": mtls,
        "access_control/enabled": acl})


def _client(port: int, ca: Pki, name: str | None, cert: Pki | None = None,
            mode: str | None = None, extra: dict[str, Any] | None = None) -> ZenohOptions:
    """A client from the shipped file (gcs's or uav1's) with the test's paths; ``name=None``:
    a client that holds only the CA (server-auth TLS, no certificate of its own)."""
    ep = (f"tls/127.0.0.1:{port}",)
    if name is None:
        return ZenohOptions(mode=mode or "client", connect=ep,
                            extra={TLS + "root_ca_certificate": ca.ca, **(extra or {})})
    cert = cert or ca
    file = "zenoh-tls-client-gcs.json5" if name == "gcs" else "zenoh-tls-client-uav1.json5"
    return ZenohOptions(config_file=str(DEPLOY / file), mode=mode, connect=ep, extra={
        TLS + "root_ca_certificate": ca.ca,
        TLS + "connect_certificate": cert.cert(name),
        TLS + "connect_private_key": cert.key(name), **(extra or {})})


@pytest.fixture
def port() -> int:
    return free_port()


def _route() -> Route:
    from gcs_bridge.routes import load_route

    return load_route(Path(__file__).resolve().parent.parent / "gcs_bridge/data/routes/case1.csv")


def _link(port: int, ca: Pki, uav: str = "uav2", **kw: Any) -> ZenohLink:
    return ZenohLink(_client(port, ca, uav, **kw), mission=MISSION, uav_id=uav, pair_id="uav1",
                     now=time.monotonic, gcs_no_fly=True)


def _track(seq: int, source: str) -> bytes:
    t = 100.0 + seq
    return m.encode_track(m.ConvoyTrackMsg(seq=seq, stamp_s=t, recent=(
        m.TrackPoint(t - 1.0, 0.0, 0.0), m.TrackPoint(t, 5.0, 0.0)), source=source))


def _plan(uav: str, seq: int) -> bytes:
    return m.encode_plan(m.PlanMsg(uav, seq, 100.0 + seq, (
        m.PlanPoint(100.0 + seq, 1.0, 2.0, 80.0), m.PlanPoint(100.5 + seq, 2.0, 2.0, 80.0))))


def _publisher_ready(session: Any) -> Any:
    """A track publisher, once the router knows a subscriber matches it (bounded wait)."""
    pub = session.declare_publisher(m.key_track(MISSION))
    assert wait_for(lambda: pub.matching_status.matching), "no subscriber matched within 3 s"
    return pub


# --- (a) the track over TLS ------------------------------------------------------------------
@pytest.mark.parametrize("mtls", [True, False], ids=["mtls", "server-auth-only"])
def test_gcs_track_over_tls_reaches_the_companion(pki, port, mtls):
    ours, _ = pki
    gcs_opts = _client(port, ours, "gcs") if mtls else _client(port, ours, None)
    with open_session(_router(port, ours, mtls=mtls, acl=mtls)), _link(port, ours) as link, \
            open_session(gcs_opts) as gcs:
        _publisher_ready(gcs).undeclare()
        clock = ManualClock(1000.0)
        builder = publish_loop(gcs, RoutePlayer(_route(), start_s=1000.0), clock,
                               mission=MISSION, config=TrackConfig(rate_hz=2.0), max_messages=8)  # the link keeps 8
        got: list[m.ConvoyTrackMsg] = []
        wait_for(lambda: bool(got.extend(r.msg for r in link.take_tracks())) or len(got) >= 8)
    assert builder.seq == 8
    assert [g.seq for g in got] == list(range(1, 9))  # all of them, in order, over TLS
    assert [g.stamp_s for g in got] == [1000.0 + 0.5 * i for i in range(8)]
    assert all(g.fix_ok for g in got) and link.counters_copy() == {}


# --- (b) mTLS: no certificate, another CA -------------------------------------------------------
def test_mtls_refuses_a_client_without_a_certificate_or_from_another_ca(pki, port):
    ours, other = pki
    with open_session(_router(port, ours)), _link(port, ours) as link, \
            open_session(_client(port, ours, "gcs")) as gcs:
        for opts in (_client(port, ours, None),  # only the CA, no certificate of its own
                     _client(port, ours, "gcs", cert=other)):  # CN gcs, but from another CA
            with pytest.raises(ZenohOpenError, match=r"Unable to connect.*; over TLS check that"):
                open_session(opts)
        # in peer mode the session opens (peers retry), but the router never lets it in
        got: list[bytes] = []
        peer = _client(port, ours, "gcs", cert=other, mode="peer", extra={"listen/endpoints": []})
        with open_session(peer) as intruder:
            intruder.declare_subscriber(m.key_track(MISSION), lambda s: got.append(b"x"))
            pub = _publisher_ready(gcs)
            pub.put(_track(1, "gcs"))
            assert wait_for(lambda: bool(link._tracks))  # the certified companion receives it
            time.sleep(0.2)  # and the intruder had as long as that, and more
            routers, peers = list(intruder.info.routers_zid()), list(intruder.info.peers_zid())
    assert [r.msg.source for r in link.take_tracks()] == ["gcs"]
    assert got == [] and routers == [] and peers == []


def test_relay_gcs_convoy_with_a_refused_certificate_is_a_clear_error(pki, port, tmp_path, capsys):
    from gcs_bridge.cli import main as relay_gcs

    ours, other = pki
    cfg = tmp_path / "intruder.json5"
    cfg.write_text((DEPLOY / "zenoh-tls-client-gcs.json5").read_text()
                   .replace("/etc/convoy-relay/tls/ca.pem", ours.ca)
                   .replace("/etc/convoy-relay/tls/", f"{other.folder}/")
                   .replace("127.0.0.1:7447", f"127.0.0.1:{port}"))
    with open_session(_router(port, ours)):
        rc = relay_gcs(["convoy", "--case", "case1", "--time", "wall", "--zenoh-config",
                        str(cfg), "--count", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert "cannot open the Zenoh session: Unable to connect" in err and "enable_mtls" in err


def test_the_companion_refuses_a_router_it_cannot_verify(pki):
    ours, other = pki
    cases = [(other, "router", {}),  # a stranger's router, certificate from another CA
             (ours, "dnsonly", {})]  # our CA, but DNS:localhost only: no IP 127.0.0.1 SAN
    for ca, server, extra in cases:
        p = free_port()
        with open_session(_router(p, ca, mtls=False, acl=False, server=server)):
            with pytest.raises(ZenohOpenError, match=r"Unable to connect.*subjectAltName"):
                open_session(_client(p, ours, "uav1", extra=extra))
    # control: the same name mismatch with the name check off connects (so it was the check)
    p = free_port()
    with open_session(_router(p, ours, mtls=False, acl=False, server="dnsonly")), \
            open_session(_client(p, ours, "uav1", extra={TLS + "verify_name_on_connect": False})
                         ) as s:
        assert list(s.info.routers_zid())


# --- (c) access control by certificate CN --------------------------------------------------------
def _exchange(port: int, ours: Pki) -> tuple[list[str], Any, Any, int]:
    """uav2's companion link listens, and so does rogue (CN rogue, our CA); rogue, uav1 and
    gcs publish a track; rogue then uav1 publish uav1's plan. Returns (track sources
    delivered to uav2, the plan seen after the rogue's, the plan seen after uav1's, how many
    tracks rogue received)."""
    eavesdropped: list[bytes] = []
    with _link(port, ours) as link:
        sessions = {n: open_session(_client(port, ours, n)) for n in ("gcs", "rogue", "uav1")}
        try:
            sessions["rogue"].declare_subscriber(  # its own put is delivered locally: not counted
                m.key_track(MISSION), lambda s: eavesdropped.append(s.payload.to_bytes()))
            _publisher_ready(sessions["gcs"]).undeclare()
            key = m.key_track(MISSION)
            sessions["rogue"].put(key, _track(1, "rogue"))
            sessions["uav1"].put(key, _track(2, "uav1"))
            sessions["gcs"].put(key, _track(3, "gcs"))
            wait_for(lambda: any(r.msg.source == "gcs" for r in link._tracks))
            time.sleep(0.2)
            got = [r.msg.source for r in link.take_tracks()]
            sessions["rogue"].put(m.key_plan(MISSION, "uav1"), _plan("uav1", 1))
            time.sleep(0.3)
            spoofed = link.pair_plan()
            sessions["uav1"].put(m.key_plan(MISSION, "uav1"), _plan("uav1", 5))
            wait_for(lambda: link.pair_plan() is not None and link.pair_plan().msg.seq == 5)  # type: ignore[union-attr]
            # a zone set: the rogue's (newer, lifting every zone), then the GCS's
            sessions["rogue"].put(m.key_no_fly(MISSION), zone_set(9, 2000.0))
            sessions["gcs"].put(m.key_no_fly(MISSION), zone_set(1, 1000.0, "school"))
            wait_for(lambda: link.no_fly_set() is not None)
            time.sleep(0.3)
            zones = link.no_fly_set()
            others = [b for b in eavesdropped if m.decode_track(b).source != "rogue"]
            return got, spoofed, (link.pair_plan(), zones), len(others)
        finally:
            for s in sessions.values():
                s.close()


def test_cert_common_names_admit_gcs_and_uav1_and_refuse_the_rogue(pki, port):
    ours, _ = pki
    with open_session(_router(port, ours)):
        got, spoofed, (plan, zones), eavesdropped = _exchange(port, ours)
    assert got == ["gcs"]  # rogue's and uav1's tracks dropped at the router
    assert zones is not None and zones.msg.seq == 1  # only CN gcs may set the no-fly zones
    assert eavesdropped == 0  # CN rogue is not in the fleet: it receives nothing
    assert spoofed is None  # rogue (a valid certificate, CN rogue) cannot publish uav1's plan
    assert plan is not None and plan.msg.seq == 5  # CN uav1 can


def test_control_without_access_control_the_rogue_gets_through(pki, port):
    ours, _ = pki
    with open_session(_router(port, ours, acl=False)):
        got, spoofed, (_, zones), eavesdropped = _exchange(port, ours)
    assert "rogue" in got and "gcs" in got and eavesdropped >= 1
    assert zones is not None and zones.msg.seq == 9  # the rogue's newer set won
    assert spoofed is not None and spoofed.msg.seq == 1


def test_the_gcs_s_table_and_relay_point_pass_the_tls_router_and_the_rogue_s_do_not(pki, port,
                                                                                     tmp_path, params):
    """Table fetch (a Zenoh query) and the relay point through the TLS router with its access
    control: only CN gcs may serve tables and publish the relay point (CN rogue, of our CA,
    neither); without the access control the rogue's relay point arrives (the control)."""
    ours, _ = pki
    with open_session(_router(port, ours)):
        res, seen = ground_services(lambda u: _client(port, ours, u), tmp_path, params)
    assert not isinstance(res, Exception), res
    assert res.replaced and set(seen) == {"gcs"}
    port2 = free_port()
    with open_session(_router(port2, ours, acl=False)):
        (tmp_path / "plain").mkdir()
        _, seen = ground_services(lambda u: _client(port2, ours, u), tmp_path / "plain", params)
    assert "rogue" in seen and "gcs" in seen


# --- the edge check before zenoh.open ----------------------------------------------------------
def _write(path: Path, text: str, mode: int = 0o600) -> str:
    path.write_text(text)
    path.chmod(mode)
    return str(path)


def _bad_cases(tmp: Path, ours: Pki) -> list[tuple[dict[str, Any], str]]:
    pem_key = Path(ours.key("uav1")).read_text()
    loose = _write(tmp / "loose.key", pem_key, 0o644)
    notpem = _write(tmp / "der.pem", "0\x82\x01 not a PEM file")
    cert_as_key = _write(tmp / "cert-as.key", Path(ours.cert("uav1")).read_text())
    good = {TLS + "root_ca_certificate": ours.ca, TLS + "connect_certificate": ours.cert("uav1"),
            TLS + "connect_private_key": ours.key("uav1")}
    return [
        ({**good, TLS + "root_ca_certificate": str(tmp / "nope.pem")}, "No such file"),
        ({**good, TLS + "root_ca_certificate": str(tmp)}, "is not a regular file"),
        ({**good, TLS + "root_ca_certificate": notpem}, "is not a PEM certificate"),
        ({**good, TLS + "connect_certificate": ours.key("uav1")}, "is not a PEM certificate"),
        ({**good, TLS + "connect_private_key": cert_as_key}, "is not a PEM private key"),
        ({**good, TLS + "connect_private_key": loose},
         "mode 0644, readable or writable by everyone; refusing it. Fix with: chmod 600"),
        ({**good, TLS + "connect_certificate": ""}, "must be a file path"),
        ({TLS + "root_ca_certificate": ours.ca, TLS + "connect_certificate": ours.cert("uav1")},
         "connect_certificate is set but connect_private_key is not"),
        ({**good, TLS + "enable_mtls": False}, "enable_mtls is not true"),
        ({TLS + "root_ca_certificate": ours.ca, TLS + "enable_mtls": True},
         "connect_certificate / connect_private_key are not set"),
    ]


def test_bad_tls_files_and_settings_are_refused_before_open(pki, tmp_path):
    ours, _ = pki
    for extra, match in _bad_cases(tmp_path, ours):
        opts = ZenohOptions(mode="client", connect=("tls/127.0.0.1:7447",),
                            extra={TLS + "enable_mtls": True, **extra})
        with pytest.raises(ZenohConfigError, match=re.escape(match)):
            build_config(opts)
    # a router's TLS listen endpoint without its own certificate
    with pytest.raises(ZenohConfigError, match=re.escape("listen endpoint tls/127.0.0.1:7447 needs")):
        build_config(ZenohOptions(listen=("tls/127.0.0.1:7447",), extra={"mode": "router"}))
    with pytest.raises(ZenohConfigError, match="listen_private_key is set but listen_cert"):
        build_config(ZenohOptions(extra={TLS + "listen_private_key": ours.key("router")}))
    # the accepted forms: the shipped files with real paths, a 0640 key, no TLS at all
    build_config(_client(7447, ours, "uav1"))
    build_config(_router(7447, ours))
    group = _write(tmp_path / "g.key", Path(ours.key("uav1")).read_text(), 0o640)
    build_config(_client(7447, ours, "uav1", extra={TLS + "connect_private_key": group}))
    build_config(ZenohOptions(mode="client", connect=("tcp/127.0.0.1:7447",)))


def test_the_shipped_files_fail_clearly_until_the_certificates_are_there():
    for name in ("router", "client-gcs", "client-uav1"):
        with pytest.raises(ZenohConfigError, match="/etc/convoy-relay/tls/"):
            build_config(ZenohOptions(config_file=str(DEPLOY / f"zenoh-tls-{name}.json5")))


def test_preflight_and_relay_gcs_say_which_file(pki, tmp_path, capsys):
    from companion.preflight import check_zenoh
    from gcs_bridge.cli import main as relay_gcs

    ours, _ = pki
    text = (DEPLOY / "zenoh-tls-client-uav1.json5").read_text()
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(text.replace("/etc/convoy-relay/tls/ca.pem", ours.ca)
                   .replace("/etc/convoy-relay/tls/uav1.pem", ours.cert("uav1")))
    check = check_zenoh(ZenohOptions(config_file=str(cfg)), MISSION, timeout_s=0.5)
    assert check.verdict == "FAIL"
    assert "connect_private_key /etc/convoy-relay/tls/uav1.key: No such file" in check.detail
    rc = relay_gcs(["convoy", "--case", "case1", "--zenoh-config", str(cfg), "--count", "1"])
    assert rc == 2
    assert "/etc/convoy-relay/tls/uav1.key: No such file" in capsys.readouterr().err


def test_the_shipped_tls_files_parse_and_allow_only_tls():
    for f in sorted(DEPLOY.glob("zenoh-tls-*.json5")):
        conf = zenoh.Config.from_file(str(f))
        assert conf.get_json("scouting/multicast/enabled") == "false", f.name
        assert conf.get_json("transport/link/protocols") == '["tls"]', f.name
        assert conf.get_json(TLS + "enable_mtls") == "true", f.name



# --- relay-gcs router: the shipped router file, edited as the docs say, in its own process ------
def _installed(tmp: Path, name: str, pki: Pki, port: int) -> str:
    """The shipped file with the certificate folder and the port an operator would set."""
    text = (DEPLOY / f"zenoh-tls-{name}.json5").read_text()
    out = tmp / f"zenoh-tls-{name}.json5"
    out.write_text(text.replace("/etc/convoy-relay/tls/", f"{pki.folder}/")
                   .replace("127.0.0.1:7447", f"127.0.0.1:{port}"))
    return str(out)


def test_relay_gcs_router_process_carries_the_track_over_mtls(pki, port, tmp_path):
    ours, _ = pki
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([*RELAY_GCS, "router", "--zenoh-config",
                             _installed(tmp_path, "router", ours, port), "--for-s", "30"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        first = proc.stdout.readline()  # type: ignore[union-attr]  # blocks until it is up
        assert "Zenoh router up" in first, first + proc.stderr.read()  # type: ignore[union-attr]
        assert f"tls/127.0.0.1:{port}" in first and "mTLS on" in first and "access control on" in first
        link = ZenohLink(ZenohOptions(config_file=_installed(tmp_path, "client-uav1", ours, port)),
                         mission=MISSION, uav_id="uav1", pair_id=None, now=time.monotonic)
        gcs_cfg = _installed(tmp_path, "client-gcs", ours, port)
        with link, open_session(ZenohOptions(config_file=gcs_cfg)) as gcs:
            pub = _publisher_ready(gcs)
            pub.put(_track(7, "gcs"))
            assert wait_for(lambda: bool(link._tracks))
        assert [r.msg.seq for r in link.take_tracks()] == [7]
        from companion.preflight import check_zenoh  # preflight's zenoh line, over mTLS

        check = check_zenoh(ZenohOptions(config_file=_installed(tmp_path, "client-uav1", ours,
                                                                port)), MISSION, timeout_s=3.0)
        assert check.verdict == "PASS" and "1 router(s)" in check.detail, check.detail
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert "Zenoh router: stopped" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


@pytest.mark.parametrize(("argv", "match"), [
    (["--zenoh-config", "CLIENT"], "has mode 'client': relay-gcs router needs a router config"),
    ([], "no listen endpoint"),
    (["--listen", "tls/127.0.0.1:7447"], "needs transport/link/tls/listen_certificate"),
    (["--listen", "tcp/127.0.0.1:1", "--zenoh-mode", "peer"], "--zenoh-mode does not apply"),
])
def test_relay_gcs_router_bad_input_is_a_clear_error(capsys, argv, match):
    from gcs_bridge.cli import main as relay_gcs

    argv = [str(DEPLOY / "zenoh-secure-client-gcs.json5") if a == "CLIENT" else a for a in argv]
    assert relay_gcs(["router", *argv]) == 2
    assert match in capsys.readouterr().err
