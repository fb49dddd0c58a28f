"""The operator reset of a contact latch in the live run: the key, the terminal, the answer."""

from __future__ import annotations

import os
import termios
from types import SimpleNamespace
from typing import Any

import pytest

from flexfence import cli
from flexfence.runtime.run import LiveRun


class _Planner:
    def __init__(self, latched: bool, accept: bool) -> None:
        self.latched = latched
        self.latch_reason = "contact seen in frame 7"
        self.accept = accept

    def reset(self) -> bool:
        if not self.accept:
            self.latch_reason = "reset refused: the contact is still seen"
            return False
        self.latched = False
        return True


def _live(latched: bool, accept: bool) -> Any:
    planner = _Planner(latched, accept)
    return SimpleNamespace(planner=planner, fence=SimpleNamespace(reset_contact=planner.reset))


@pytest.mark.parametrize(
    ("latched", "accept", "answer"),
    [
        (True, True, "contact latch reset by the operator"),
        (True, False, "reset refused: the contact is still seen"),
        (False, True, "no contact latched: nothing to reset"),
    ],
)
def test_live_reset_answers_with_the_planners_verdict(
    latched: bool, accept: bool, answer: str
) -> None:
    live = _live(latched, accept)
    assert LiveRun.reset_contact(live) == answer
    assert live.planner.latched == (latched and not accept)


def test_keys_come_from_a_terminal_without_enter_and_the_terminal_is_restored() -> None:
    master, slave = os.openpty()
    with os.fdopen(slave, "rb", buffering=0) as stream:
        before = termios.tcgetattr(slave)
        with cli._Keys(stream) as keys:
            assert keys.interactive
            assert not termios.tcgetattr(slave)[3] & termios.ICANON  # no line buffering
            os.write(master, b"r")
            assert keys.wait(1.0) == "r"
            assert keys.wait(0.01) == ""
        assert termios.tcgetattr(slave) == before
    os.close(master)


def test_no_terminal_no_keys(tmp_path: Any) -> None:
    with (tmp_path / "stdin").open("w+b") as stream, cli._Keys(stream) as keys:
        assert not keys.interactive
        assert keys.wait(0.0) == ""


class _PressR:
    """Stand-in keys: 'r' pressed once, on the first wait."""

    interactive = True

    def __init__(self) -> None:
        self.pressed = False

    def __enter__(self) -> _PressR:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def wait(self, timeout_s: float) -> str:
        if self.pressed:
            return ""
        self.pressed = True
        return "R"


def test_the_live_line_sends_a_reset_on_the_key_and_shows_the_answer(
    capsys: pytest.CaptureFixture[str],
) -> None:
    calls: list[int] = []
    status = {
        "t_s": 1.0, "mode": "combined", "fps": 10.0, "reaction_ms": {"p99": 5.0},
        "stop_reason": "contact seen in frame 7", "speed_fraction": 0.0, "command_reason": "",
    }  # fmt: skip

    def reset_contact() -> str:
        calls.append(1)
        return "reset refused: the contact is still seen"

    live = SimpleNamespace(status=lambda: status, reset_contact=reset_contact)
    cli._live_status(live, 0.3, keys=_PressR())  # type: ignore[arg-type]
    assert calls == [1]
    assert "reset refused: the contact is still seen" in capsys.readouterr().err
