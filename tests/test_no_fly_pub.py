"""``relay-gcs no-fly``: the zone file re-read on change (a bad edit keeps the set in force),
and the command as a separate OS process feeding a companion's ZenohLink over real Zenoh."""

from __future__ import annotations

import os
import subprocess
import time

import pytest

from companion.frames import GeoOrigin
from companion.no_fly import NoFlyError
from companion.zenoh_link import ZenohLink
from companion.zenoh_session import ZenohOptions
from gcs_bridge.cli import main
from gcs_bridge.no_fly_pub import ZoneFile
from tests.test_companion_zenoh import wait
from tests.test_convoy_publisher import RELAY_GCS, _env, free_port

ORIGIN = GeoOrigin(51.9, 4.45, 0.0)
ONE = '[[zone]]\nname = "school"\nx_m = 100\ny_m = 50\nradius_m = 25\n'
TWO = ONE + '[[zone]]\nname = "crane"\nx_m = -40\ny_m = 10\nradius_m = 12\n'


def write(path, text: str) -> None:
    path.write_text(text)
    st = os.stat(path)  # make the change visible to a stat() within the same tick
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))


def test_a_changed_file_is_a_new_set_and_a_bad_edit_keeps_the_old(tmp_path) -> None:
    p = tmp_path / "z.toml"
    write(p, ONE)
    clock = iter(float(t) for t in range(100, 200))
    zf = ZoneFile(p, ORIGIN, wall=lambda: next(clock))
    assert zf.msg.seq == 1 and zf.msg.zones.names == ("school",) and zf.msg.stamp_s == 100.0
    assert not zf.poll().changed  # untouched
    write(p, TWO)
    poll = zf.poll()
    assert poll.changed and poll.msg.seq == 2 and poll.msg.zones.names == ("school", "crane")
    assert poll.msg.stamp_s > 100.0
    write(p, TWO)  # touched, same zones: no new set
    assert not zf.poll().changed and zf.msg.seq == 2
    write(p, TWO.replace("radius_m = 12", "radius_m = -12"))
    poll = zf.poll()
    assert not poll.changed and poll.msg.seq == 2 and "radius_m must be in" in poll.error
    assert "set 2 stays in force" in poll.error
    p.unlink()
    poll = zf.poll()
    assert "gone; set 2 stays in force" in poll.error and poll.msg.zones.names == ("school", "crane")
    write(p, "")  # an empty file lifts the zones
    poll = zf.poll()
    assert poll.changed and poll.msg.seq == 3 and poll.msg.zones.zones == ()


def test_the_first_read_must_succeed(tmp_path) -> None:
    with pytest.raises(NoFlyError, match="cannot read"):
        ZoneFile(tmp_path / "none.toml", ORIGIN)


@pytest.mark.parametrize("extra, match", [
    (["--period", "0"], "--period 0 must be in"),
    (["--count", "0"], "--count must be at least 1"),
    (["--origin", "north"], "--origin 'north' must be LAT,LON"),
    (["--mission", "a/b"], "mission"),
])
def test_bad_arguments_are_clear_errors(tmp_path, capsys, extra, match) -> None:
    p = tmp_path / "z.toml"
    write(p, ONE)
    assert main(["no-fly", str(p), *extra]) == 2
    assert match in capsys.readouterr().err


def test_bad_zone_file_is_refused_before_zenoh(tmp_path, capsys) -> None:
    p = tmp_path / "z.toml"
    write(p, ONE.replace("radius_m", "radius"))
    assert main(["no-fly", str(p)]) == 2
    assert "unknown key(s) radius" in capsys.readouterr().err


def test_the_command_feeds_a_companion_and_follows_edits(tmp_path) -> None:
    p = tmp_path / "z.toml"
    write(p, ONE)
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([*RELAY_GCS, "no-fly", str(p), "--mission", "nfz", "--period", "0.2",
                             "--listen", ep], env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        with ZenohLink(ZenohOptions(mode="peer", connect=(ep,)), mission="nfz", uav_id="uav1",
                       pair_id=None, now=time.monotonic, gcs_no_fly=True) as zl:
            assert wait(lambda: zl.no_fly_set() is not None, 30.0), proc.stderr
            first = zl.no_fly_set().msg
            assert first.seq == 1 and first.zones.names == ("school",)
            write(p, TWO)
            assert wait(lambda: zl.no_fly_set().msg.seq == 2, 10.0)
            assert zl.no_fly_set().msg.zones.names == ("school", "crane")
            write(p, "[[zone]]\nx_m = 1\n")  # a bad edit: the set in force stays
            time.sleep(1.0)
            assert zl.no_fly_set().msg.seq == 2
            assert sum(zl.counters_copy().values()) == 0  # nothing malformed was sent
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=20)
    assert "zone set 1 (1 zones): school: (100, 50) m, r 25 m" in out
    assert "zone set 2 (2 zones)" in out
    assert "radius_m is missing" in err or "the centre needs" in err, err
    assert "set 2 stays in force" in err


def test_stamps_never_go_back_and_a_restart_continues_past_the_last_set(tmp_path) -> None:
    from companion.messages import NoFlyMsg
    from companion.no_fly import NoFlyZones
    from companion.no_fly_live import LiveZones, Offer
    from gcs_bridge.no_fly_pub import default_state_path

    p = tmp_path / "z.toml"
    write(p, ONE)
    state = default_state_path(p)
    assert state == tmp_path / ".z.toml.last-set.json"
    board = LiveZones(NoFlyZones("", (), ()), slots=8)  # what a companion holds
    zf = ZoneFile(p, ORIGIN, wall=lambda: 100.0, state=state)
    assert (zf.msg.seq, zf.msg.stamp_s) == (1, 100.0) and zf.note == ""
    assert board.offer(zf.msg) is Offer.APPLIED
    write(p, TWO)
    msg2 = zf.poll().msg  # the clock did not move: the stamp still does
    assert msg2.seq == 2 and msg2.stamp_s > 100.0 and board.offer(msg2) is Offer.APPLIED
    # restarted on a GCS whose clock is now 10 min behind: it continues past set 2
    again = ZoneFile(p, ORIGIN, wall=lambda: 100.0 - 600.0, state=state)
    assert again.msg.seq == 3 and again.msg.stamp_s > msg2.stamp_s
    assert board.offer(again.msg) is Offer.APPLIED and board.gcs_seq == 3
    # without the state file, the old behaviour: set 1 on the wall clock, which loses
    lost = ZoneFile(p, ORIGIN, wall=lambda: 100.0 - 600.0)
    assert lost.msg.seq == 1 and board.offer(lost.msg) is Offer.SAME
    assert isinstance(lost.msg, NoFlyMsg)


@pytest.mark.parametrize("content, match", [
    ("{not json", "unusable"),
    ('{"stamp_s": "x", "seq": 2}', "unusable"),
    ('{"stamp_s": 10.0, "seq": -1}', "unusable"),
    ('{"stamp_s": NaN, "seq": 1}', "unusable"),
    ('{"seq": 1}', "unusable"),
])
def test_a_bad_state_file_is_said_and_the_wall_clock_orders(tmp_path, content, match) -> None:
    p = tmp_path / "z.toml"
    write(p, ONE)
    st = tmp_path / "state.json"
    st.write_text(content)
    zf = ZoneFile(p, ORIGIN, wall=lambda: 100.0, state=st)
    assert match in zf.note and (zf.msg.seq, zf.msg.stamp_s) == (1, 100.0)


def test_an_unwritable_state_file_is_said(tmp_path) -> None:
    p = tmp_path / "z.toml"
    write(p, ONE)
    zf = ZoneFile(p, ORIGIN, wall=lambda: 100.0, state=tmp_path / "no-such-dir" / "s.json")
    assert "cannot be written" in zf.note and zf.msg.seq == 1


def test_the_command_restarted_continues_the_numbering(tmp_path) -> None:
    p = tmp_path / "z.toml"
    write(p, ONE)
    cmd = [*RELAY_GCS, "no-fly", str(p), "--mission", "nfs", "--period", "0.1", "--count", "2",
           "--listen", "tcp/127.0.0.1:0"]
    first = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=60)
    assert first.returncode == 0, first.stderr
    assert "zone set 1 (1 zones)" in first.stdout
    second = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=60)
    assert second.returncode == 0, second.stderr
    assert "zone set 2 (1 zones)" in second.stdout  # not set 1 again
    assert (tmp_path / ".z.toml.last-set.json").is_file()
    third = subprocess.run([*cmd, "--no-state"], env=_env(), capture_output=True, text=True,
                           timeout=60)
    assert "zone set 1 (1 zones)" in third.stdout
