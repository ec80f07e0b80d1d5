"""The secure Zenoh configuration (companion/deploy/zenoh-secure-*.json5) on real Zenoh
sessions on 127.0.0.1: user/password authentication and access control at the router, so
only the GCS may publish convoy/track and only UAV <id> may publish uav/<id>/*. The
companion's own ZenohLink is the receiver. A control run with the plain config shows the
same rogue track IS delivered without it (so the test can fail)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from companion import messages as m
from companion.zenoh_link import ZenohLink
from companion.zenoh_session import ZenohOptions, open_session
from tests.deploy_support import free_port, ground_services, wait_for, zone_set

DEPLOY = Path(__file__).resolve().parent.parent / "companion" / "deploy"
USERS = {"gcs": "pw-gcs-123", "uav1": "pw-uav1-123", "uav2": "pw-uav2-123",
         "rogue": "pw-rogue-123"}


def _client(port: int, user: str | None, password: str | None = None,
            secure: bool = True) -> ZenohOptions:
    if not secure:
        return ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    return ZenohOptions(config_file=str(DEPLOY / "zenoh-secure-client-gcs.json5"),
                        extra={"connect/endpoints": [f"tcp/127.0.0.1:{port}"],
                               "transport/auth/usrpwd/user": user,
                               "transport/auth/usrpwd/password": password or USERS[str(user)]})


@pytest.fixture
def router(tmp_path) -> Iterator[tuple[int, bool]]:
    yield from _router(tmp_path, secure=True)


@pytest.fixture
def plain_router(tmp_path) -> Iterator[tuple[int, bool]]:
    yield from _router(tmp_path, secure=False)


def _router(tmp_path: Path, secure: bool) -> Iterator[tuple[int, bool]]:
    port = free_port()
    users = tmp_path / "zenoh-users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    users.chmod(0o600)
    if secure:
        opts = ZenohOptions(config_file=str(DEPLOY / "zenoh-secure-router.json5"),
                            extra={"listen/endpoints": [f"tcp/127.0.0.1:{port}"],
                                   "transport/auth/usrpwd/dictionary_file": str(users)})
    else:
        opts = ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",), extra={"mode": "router"})
    with open_session(opts):
        yield port, secure


def _track(seq: int, source: str, x: float) -> bytes:
    t = 100.0 + seq
    return m.encode_track(m.ConvoyTrackMsg(seq=seq, stamp_s=t, recent=(
        m.TrackPoint(t - 1.0, x - 5.0, 0.0), m.TrackPoint(t, x, 0.0)), source=source))


def _plan(uav: str, seq: int) -> bytes:
    return m.encode_plan(m.PlanMsg(uav, seq, 100.0 + seq, (
        m.PlanPoint(100.0 + seq, 1.0, 2.0, 80.0), m.PlanPoint(100.5 + seq, 2.0, 2.0, 80.0))))


def _exchange(port: int, secure: bool) -> tuple[list[str], Any]:
    """uav2's companion link listens (with --gcs-no-fly); the GCS, a rogue user and uav1
    publish a track, the rogue and uav1 publish uav1's plan, and the rogue and the GCS a
    no-fly zone set (the rogue's newer, lifting every zone). Returns the track sources
    delivered, the pair plan seen and the zone set in force."""
    link = ZenohLink(_client(port, "uav2", secure=secure), mission="demo", uav_id="uav2",
                     pair_id="uav1", now=time.monotonic, gcs_no_fly=True)
    got: list[str] = []
    with link:
        sessions = {u: open_session(_client(port, u, secure=secure))
                    for u in ("gcs", "rogue", "uav1")}
        try:
            time.sleep(0.4)  # declarations propagate through the router
            key = m.key_track("demo")
            sessions["rogue"].put(key, _track(1, "rogue", 999.0))
            sessions["uav1"].put(key, _track(2, "uav1", 888.0))
            sessions["gcs"].put(key, _track(3, "gcs", 10.0))
            wait_for(lambda: any(r.msg.source == "gcs" for r in link._tracks))
            time.sleep(0.2)
            got = [r.msg.source for r in link.take_tracks()]
            sessions["rogue"].put(m.key_plan("demo", "uav1"), _plan("uav1", 50))  # spoof
            time.sleep(0.3)
            spoofed = link.pair_plan()
            sessions["uav1"].put(m.key_plan("demo", "uav1"), _plan("uav1", 5))
            wait_for(lambda: link.pair_plan() is not None)
            sessions["rogue"].put(m.key_no_fly("demo"), zone_set(9, 2000.0))  # lifts the zones
            sessions["gcs"].put(m.key_no_fly("demo"), zone_set(1, 1000.0, "school"))
            wait_for(lambda: link.no_fly_set() is not None)
            time.sleep(0.3)
            return got, (spoofed, link.pair_plan(), link.no_fly_set())
        finally:
            for s in sessions.values():
                s.close()


def test_only_the_gcs_track_and_uav1s_own_plan_are_delivered(router):
    port, secure = router
    got, (spoofed, plan, zones) = _exchange(port, secure)
    assert got == ["gcs"]  # the rogue's and uav1's tracks were dropped at the router
    assert spoofed is None  # the rogue could not publish on uav/uav1/plan
    assert plan is not None and plan.msg.seq == 5  # uav1 could
    # only the GCS may set the zones: the rogue's set (which lifted them) never arrived
    assert zones is not None and zones.msg.seq == 1 and zones.msg.zones.names == ("school",)


def test_control_without_the_secure_config_the_rogue_gets_through(plain_router):
    port, secure = plain_router
    got, (spoofed, _, zones) = _exchange(port, secure)
    assert "rogue" in got and "gcs" in got
    assert spoofed is not None and spoofed.msg.seq == 50
    assert zones is not None and zones.msg.seq == 9  # the rogue's newer set won


def test_the_gcs_s_table_and_relay_point_pass_the_secure_router_and_a_rogue_s_do_not(
        router, tmp_path, params):
    port, secure = router
    res, seen = ground_services(lambda u: _client(port, u, secure=secure), tmp_path, params)
    assert not isinstance(res, Exception), res  # the board fetched and verified the table
    assert res.replaced and (tmp_path / "board.table").read_bytes() == (tmp_path / "gcs.table").read_bytes()
    assert seen and set(seen) == {"gcs"}  # the rogue's relay point was dropped at the router


def test_control_the_plain_router_lets_the_rogue_s_queryable_and_relay_point_through(
        plain_router, tmp_path, params):
    port, secure = plain_router
    res, seen = ground_services(lambda u: _client(port, u, secure=secure), tmp_path, params)
    assert "rogue" in seen and "gcs" in seen
    # the rogue's junk reply reaches the board too (its fetch is refused or races the GCS's)
    print(f"PLAIN ROUTER: fetch -> {res!r}")


def test_wrong_password_or_no_credentials_cannot_connect(router):
    port, _ = router
    for user, pw in (("gcs", "wrong-password"), ("nobody", "pw")):
        with pytest.raises(Exception, match="connect"):
            open_session(_client(port, user, pw))
    plain = ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    with pytest.raises(Exception, match="connect"):
        open_session(plain)


def test_the_deploy_files_parse_and_keep_scouting_off():
    for f in sorted(DEPLOY.glob("zenoh-secure-*.json5")):
        conf = zenoh.Config.from_file(str(f))
        assert conf.get_json("scouting/multicast/enabled") == "false", f.name
        assert "CHANGE-ME" in f.read_text()  # no real password is shipped
