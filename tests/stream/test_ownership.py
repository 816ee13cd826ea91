"""Stream ownership (issue 11, item 2): a stream opened with a session token
accepts frames, hellos and ends only with that token; anything else is
rejected as not_owner and leaves the stream exactly as it was."""

from __future__ import annotations

import numpy as np
import pytest

from tests.stream.helpers import FakeIndex, FakeMatcher
from torquematch.index.io import load_motion
from torquematch.stream import protocol as P
from torquematch.stream.daemon import Daemon
from torquematch.stream.ownership import new_session, with_session
from torquematch.stream.replay import stream_messages


@pytest.fixture(scope="module")
def clips(sample_dir):
    h = sample_dir / "hdm05"
    return [load_motion(h / "HDM_dg_squat1Reps_033_120.amc"), load_motion(h / "HDM_dg_kickLFront1Reps_017_120.amc")]


def _daemon() -> Daemon:
    return Daemon(FakeIndex(), matcher_factory=FakeMatcher)


def _owned(clip, stream: str, session: str) -> list[dict]:
    return [with_session(m, session) for m in stream_messages([clip], stream)]


def _attacks(clips, stream: str) -> list[dict]:
    """What a foreign peer sent in the issue: an end, a frame with seq 2^63-1,
    a frame one million seconds ahead, a hello with another skeleton."""
    c = clips[0]
    root = c.local_positions_m[5, 0] / c.length_unit_m
    frame = P.frame_message(stream, 2**63 - 1, 0.5, root_pos=root, rotations=c.local_rotations[5])
    late = P.frame_message(stream, 10, 1e6, root_pos=root, rotations=c.local_rotations[5])
    other = next(iter(stream_messages([clips[1]], stream)))
    other["skeleton"]["offsets"] = np.asarray(other["skeleton"]["offsets"]) * 2  # another skeleton
    return [P.end_message(stream), frame, late, other]


def _signature(reports: list[dict]) -> list[tuple]:
    return [(r["type"], r.get("time_s"), r.get("frames_in")) for r in reports]


def test_foreign_messages_cannot_touch_an_owned_stream(clips):
    session = new_session()
    good = _owned(clips[0], "cam", session)
    alone = _daemon()
    ref = [r for m in good for r in alone.handle_message(m)]
    d = _daemon()
    d.limiter.burst = 100  # every rejection reported (rate limiting has its own test)
    reports: list[dict] = []
    attacks = _attacks(clips, "cam")
    forged = [with_session(dict(m), "guessed") for m in attacks]  # a wrong token is no better than none
    hostile = attacks + forged
    step = len(good) // (len(hostile) + 2)
    for i, m in enumerate(good):
        if i and i % step == 0 and hostile:
            rej = d.handle_message(hostile.pop(0))
            assert [(r["type"], r["code"]) for r in rej] == [("error", "not_owner")], rej
            reports.extend(rej)
        reports.extend(d.handle_message(m))
    assert not hostile
    mine = [r for r in reports if r["type"] != "error"]
    assert _signature(mine) == _signature(ref)  # the owner's stream is exactly as if alone
    assert mine[-1]["type"] == "stream_end" and mine[-1]["errors"] == 0
    assert d.error_counts("cam") == {"not_owner": 8}


def test_an_identical_resent_hello_stays_a_noop_and_the_owner_may_restart(clips):
    session = new_session()
    msgs = _owned(clips[0], "cam", session)
    d = _daemon()
    for m in msgs[:30]:
        d.handle_message(m)
    assert d.handle_message(dict(msgs[0])) == []  # senders re-send their hello at an interval
    assert d.streams["cam"].frames_in == 29
    other = with_session(next(iter(stream_messages([clips[1]], "cam"))), session)
    other["skeleton"]["offsets"] = np.asarray(other["skeleton"]["offsets"]) * 2
    out = d.handle_message(other)  # the owner's own new skeleton: the old stream ends, a new one starts
    assert [r["type"] for r in out if r["type"] != "warning"][-2:] == ["stream_end", "stream_start"]  # (suspect_units)
    assert d.streams["cam"].frames_in == 0 and d.streams["cam"].session == session


def test_unowned_streams_keep_the_v1_behaviour(clips):
    d = _daemon()
    msgs = list(stream_messages([clips[0]], "old"))
    for m in msgs[:30]:
        d.handle_message(m)
    out = d.handle_message(P.end_message("old"))  # anyone may end an unowned stream
    assert out[-1]["type"] == "stream_end" and "old" not in d.streams


def test_an_owned_stream_ended_by_its_owner_can_be_reopened_by_anyone(clips):
    d = _daemon()
    msgs = _owned(clips[0], "cam", "first")
    for m in msgs[:30] + [msgs[-1]]:
        d.handle_message(m)
    assert "cam" not in d.streams
    assert d.handle_message(with_session(dict(msgs[0]), "second"))[0]["type"] == "stream_start"
    assert d.streams["cam"].session == "second"


@pytest.mark.parametrize("bad", [5, "", "x" * 129, ["a"]])
def test_a_malformed_session_is_a_schema_error(clips, bad):
    d = _daemon()
    hello = {**next(iter(stream_messages([clips[0]], "cam"))), "session": bad}
    (rep,) = d.handle_message(hello)
    assert rep["code"] == "bad_schema" and "session" in rep["message"] and "cam" not in d.streams


def test_foreign_messages_in_a_batch_cannot_touch_an_owned_stream(clips):
    """The same attacks, inside the batches Server.dispatch hands to
    Daemon.handle_batch: rejected, and the owner's reports are as if alone."""
    session = new_session()
    good = [P.encode(m) for m in _owned(clips[0], "cam", session)]
    alone = _daemon()
    ref = [r for m in good for r in alone.handle_bytes(m)]
    hostile = _attacks(clips, "cam")
    hostile = [P.encode(m) for m in hostile + [with_session(dict(m), "guessed") for m in hostile]]
    mixed = list(good[:-1])
    step = len(mixed) // (len(hostile) + 1)
    for k, m in enumerate(hostile):  # spread over the stream, before its end
        mixed.insert((k + 1) * step + k, m)
    mixed.append(good[-1])
    d = _daemon()
    d.limiter.burst = 100
    reports = [r for i in range(0, len(mixed), 64) for r in d.handle_batch(mixed[i : i + 64])]
    assert [r["code"] for r in reports if r["type"] == "error"] == ["not_owner"] * 8
    mine = [r for r in reports if r["type"] != "error"]
    assert _signature(mine) == _signature(ref)
    assert mine[-1]["type"] == "stream_end" and mine[-1]["errors"] == 0
