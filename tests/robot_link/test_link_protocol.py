"""The XML protocol: parsing, encoding, framing, and a property test of the parser."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flexfence.errors import ProtocolError
from flexfence.robot import protocol as p
from robot_link.fuzzing import mutate, mutations

VALID = [
    p.encode_request(p.Request(1, (p.ReadSymbol("POSE"), p.ReadSymbol("STATE")))),
    p.encode_request(
        p.Request(
            2,
            (
                p.WriteSymbol("SPEED", 50.0),
                p.WriteSymbol("MOVE_MODE", "LINEAR"),
                p.WriteSymbol("GOAL", (900.0, 0.0, 1200.0, 0.0, 90.0, 0.0)),
            ),
        )
    ),
    p.encode_request(p.Request(3, (p.Stop(),))),
    p.encode_request(p.Request(4, (p.Status(),))),
    p.encode_request(p.Request(5, (p.Control("claim"),))),
]


@pytest.mark.parametrize("frame", VALID)
def test_requests_round_trip(frame: bytes) -> None:
    request = p.parse_request(frame)
    assert p.encode_request(request) == frame


def test_reply_round_trip_and_error() -> None:
    reply = p.Reply(9, values=(("POSE", (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)), ("STOP", True)))
    assert p.parse_reply(p.encode_reply(reply)) == reply
    err = p.parse_reply(p.encode_reply(p.error_reply(9, p.ErrorCode.BAD_VALUE, "x <&> y")))
    assert err.error_code is p.ErrorCode.BAD_VALUE and err.error_message == "x <&> y"


@pytest.mark.parametrize(
    ("frame", "code"),
    [
        (b"<RSVCMD><clientStamp>1</clientStamp><status/>", p.ErrorCode.MALFORMED),
        (b"<RSVCMD><clientStamp>x</clientStamp><status/></RSVCMD>", p.ErrorCode.MALFORMED),
        (b"<RSVCMD><clientStamp>0</clientStamp><status/></RSVCMD>", p.ErrorCode.MALFORMED),
        (b"<RSVCMD><clientStamp>1</clientStamp><fly/></RSVCMD>", p.ErrorCode.UNKNOWN_COMMAND),
        (
            b'<RSVCMD><clientStamp>1</clientStamp><symbolApi><read name="FOO"/></symbolApi>'
            b"</RSVCMD>",
            p.ErrorCode.UNKNOWN_SYMBOL,
        ),
        (
            b'<RSVCMD><clientStamp>1</clientStamp><symbolApi><write name="POSE">1 2 3 4 5 6'
            b"</write></symbolApi></RSVCMD>",
            p.ErrorCode.READ_ONLY,
        ),
        (
            b'<RSVCMD><clientStamp>1</clientStamp><symbolApi><write name="SPEED">150</write>'
            b"</symbolApi></RSVCMD>",
            p.ErrorCode.BAD_VALUE,
        ),
        (
            b'<RSVCMD><clientStamp>1</clientStamp><symbolApi><write name="GOAL">1 2 nan 4 5 6'
            b"</write></symbolApi></RSVCMD>",
            p.ErrorCode.BAD_VALUE,
        ),
        (
            b"<RSVCMD><clientStamp>1</clientStamp><symbolApi>"
            + b'<read name="POSE"/>' * (p.MAX_SYMBOLS_PER_MESSAGE + 1)
            + b"</symbolApi></RSVCMD>",
            p.ErrorCode.TOO_MANY_SYMBOLS,
        ),
        (b"<RSVCMD>" + b" " * p.MAX_MESSAGE_BYTES + b"</RSVCMD>", p.ErrorCode.OVERSIZED),
    ],
)
def test_bad_requests_get_their_error_code(frame: bytes, code: p.ErrorCode) -> None:
    with pytest.raises(p.CommandError) as info:
        p.parse_request(frame)
    assert info.value.code is code


def test_entities_and_dtds_are_refused() -> None:
    bomb = (
        b'<?xml version="1.0"?><!DOCTYPE RSVCMD [<!ENTITY a "aaaaaaaaaa">'
        b'<!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;">]>'
        b"<RSVCMD><clientStamp>1</clientStamp><status/>&b;</RSVCMD>"
    )
    external = (
        b'<!DOCTYPE RSVCMD [<!ENTITY x SYSTEM "file:///etc/passwd">]>'
        b"<RSVCMD><clientStamp>1</clientStamp><status/>&x;</RSVCMD>"
    )
    for frame in (bomb, external):
        with pytest.raises(p.CommandError) as info:
            p.parse_request(frame)
        assert info.value.code is p.ErrorCode.MALFORMED


def test_framer_splits_joins_and_resynchronises() -> None:
    a, b = VALID[0], VALID[2]
    framer = p.Framer()
    stream = a + b"  garbage " + b[:20] + a + b
    events = []
    for i in range(0, len(stream), 7):  # arbitrary TCP segmentation
        events += framer.feed(stream[i : i + 7])
    kinds = [e if isinstance(e, bytes) else e.code for e in events]
    assert kinds == [
        a.strip(),
        p.ErrorCode.UNKNOWN_COMMAND,
        p.ErrorCode.TRUNCATED,
        a.strip(),
        b.strip(),
    ]
    assert not framer.pending


def test_framer_oversized_then_recovers() -> None:
    framer = p.Framer(max_bytes=256)
    events = framer.feed(b"<RSVCMD><clientStamp>5</clientStamp>" + b"x" * 400)
    assert [e.code for e in events if isinstance(e, p.FrameError)] == [p.ErrorCode.OVERSIZED]
    assert events[0].stamp == 5  # type: ignore[union-attr]
    assert framer.feed(b"yyy</RSVCMD>" + VALID[3]) == [VALID[3].strip()]


def test_framer_expire_reports_truncated() -> None:
    framer = p.Framer()
    assert framer.feed(VALID[1][:45]) == []
    (event,) = framer.expire()
    assert isinstance(event, p.FrameError) and event.code is p.ErrorCode.TRUNCATED
    assert event.stamp == 2


def test_pose_conversion_round_trip() -> None:
    pose = (812.5, -120.0, 950.0, 30.0, -20.0, 170.0)
    back = p.matrix_to_pose(p.pose_to_matrix(pose))
    np.testing.assert_allclose(back, pose, atol=1e-9)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(base=st.sampled_from(VALID), ops=mutations)
def test_parser_never_fails_other_than_protocol_error_on_mutations(
    base: bytes, ops: list[tuple[int, int, int]]
) -> None:
    frame = mutate(base, ops)
    try:
        p.parse_request(frame)
    except ProtocolError:
        pass
    framer = p.Framer()
    events = framer.feed(frame) + framer.expire()
    assert all(isinstance(e, bytes | p.FrameError) for e in events)


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=600) | st.text(max_size=300).map(str.encode))
def test_parser_on_random_bytes(data: bytes) -> None:
    with pytest.raises(ProtocolError):
        p.parse_request(data)
    with pytest.raises(ProtocolError):
        p.parse_reply(data)
