"""Planted bugs in the robot link: each one applied, the tests that should catch it run,
the file restored. ``python tests/robot_link/plant_bugs.py [index ...]`` prints one JSON
line per bug with the first failing test. Not collected by pytest (a tool, not a test);
it edits files in place while it runs, so do not edit or commit meanwhile.
"""

# ruff: noqa: E501  (the bugs are literal source lines; splitting them would hide what changes)

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
P = "src/flexfence/robot/protocol.py"
C = "src/flexfence/robot/controller_sim.py"
M = "src/flexfence/robot/motion.py"
K = "src/flexfence/robot/kinematics.py"
L = "tests/robot_link/"
Edit = tuple[str, str]

BUGS: list[tuple[str, str, str | list[Edit], str | None, list[str] | None]] = [
    (
        "off-by-one: 16 items refused",
        P,
        "if len(items) > MAX_SYMBOLS_PER_MESSAGE:",
        "if len(items) >= MAX_SYMBOLS_PER_MESSAGE:",
        [L + "test_link_doc.py", L + "test_link_protocol.py"],
    ),
    (
        "off-by-one: 17 items accepted",
        P,
        "if len(items) > MAX_SYMBOLS_PER_MESSAGE:",
        "if len(items) > MAX_SYMBOLS_PER_MESSAGE + 1:",
        [L + "test_link_doc.py", L + "test_link_protocol.py"],
    ),
    (
        "off-by-one: stamp 2^31-1 refused",
        P,
        "if not 0 <= stamp <= MAX_STAMP:",
        "if not 0 <= stamp < MAX_STAMP:",
        [L + "test_link_doc.py"],
    ),
    (
        "off-by-one: 4096-byte frame oversized",
        P,
        "if end >= 0 and end + len(END_TAG) <= self.max_bytes:",
        "if end >= 0 and end + len(END_TAG) < self.max_bytes:",
        [L + "test_link_doc.py"],
    ),
    (
        "flipped range: SPEED 100 refused",
        P,
        "if not lo <= float(value) <= hi:",
        "if not lo <= float(value) < hi:",
        [L + "test_link_doc.py"],
    ),
    (
        "flipped comparison: watchdog fires at exactly watchdog_s",
        C,
        "if silent_s <= self.watchdog_s:",
        "if silent_s < self.watchdog_s:",
        [L + "test_link_faults.py"],
    ),
    (
        "flipped comparison: watchdog fires while the client talks",
        C,
        "if silent_s <= self.watchdog_s:",
        "if silent_s >= self.watchdog_s:",
        [L + "test_link_faults.py"],
    ),
    (
        "unit slip: WATCHDOG_MS reports seconds",
        C,
        "return self.watchdog_s * 1000.0",
        "return self.watchdog_s",
        [L + "test_link_doc.py", L + "test_link_config.py"],
    ),
    (
        "unit slip: cycle_s = loop_period_ms",
        C,
        "cycle_s=r.loop_period_ms / 1000.0,",
        "cycle_s=r.loop_period_ms,",
        [L + "test_link_config.py", L + "test_link_doc.py"],
    ),
    (
        "unit slip: stop reaction ms as s",
        M,
        "stop_reaction_s=r.stop_reaction_ms / 1000.0,",
        "stop_reaction_s=r.stop_reaction_ms / 100.0,",
        [L + "test_link_config.py", L + "test_link_motion.py"],
    ),
    (
        "re-arm does nothing: watchdog_fired never cleared",
        C,
        "                    conn.last_reply_s = self.clock.now()\n                    conn.watchdog_fired = False\n",
        "                    conn.last_reply_s = self.clock.now()\n",
        [L + "test_link_faults.py"],
    ),
    (
        "watchdog clock from request arrival",
        C,
        [
            ("                    conn.last_reply_s = self.clock.now()\n", ""),
            (
                "    def _answer(self, conn: _Connection, event: p.FrameEvent) -> p.Reply:\n        now = self.clock.now()\n",
                "    def _answer(self, conn: _Connection, event: p.FrameEvent) -> p.Reply:\n        now = self.clock.now()\n        if conn is self._controller:\n            conn.last_reply_s = now\n",
            ),
        ],
        None,
        None,
    ),
    (
        "a monitor's traffic feeds the controlling client's watchdog",
        C,
        "                if conn is self._controller:\n                    # The watchdog counts the client's silence from this reply, sent now.\n                    conn.last_reply_s = self.clock.now()\n                    conn.watchdog_fired = False\n",
        "                if self._controller is not None:\n                    self._controller.last_reply_s = self.clock.now()\n                    self._controller.watchdog_fired = False\n",
        [L + "test_link_flood.py"],
    ),
    (
        "one connection's whole read answered in one step (no fairness)",
        C,
        "REQUESTS_PER_STEP = 1\n",
        "REQUESTS_PER_STEP = 10**6\n",
        [L + "test_link_flood.py"],
    ),
    (
        "idle connections never closed",
        C,
        "timeout = self.config.frame_timeout_s if partial else self.idle_timeout_s",
        "timeout = self.config.frame_timeout_s if partial else None",
        [L + "test_link_flood.py"],
    ),
    (
        "the controlling client's watchdog setting survives its release",
        C,
        "        self._controller = None\n        self.watchdog_s = self.config.watchdog_s\n",
        "        self._controller = None\n",
        [L + "test_link_flood.py"],
    ),
    (
        "stop hold ignored by goals",
        C,
        "others = [peer for peer in sorted(self._holds) if peer != conn.peer]",
        "others: list[str] = []",
        [L + "test_link_stops.py"],
    ),
    (
        "STOP = 0 releases nothing",
        C,
        "if self._holds.pop(conn.peer, None) is not None:",
        "if self._holds.get(conn.peer) is None:",
        [L + "test_link_stops.py"],
    ),
    (
        "not all-or-nothing: staging applied while validating",
        C,
        '                actions.append(_Action("stage", name, value))\n',
        '                self._stage(name, value)\n                actions.append(_Action("stage", name, value))\n',
        [L + "test_link_doc.py"],
    ),
    (
        "release mid-motion: only MOVING counts",
        C,
        'if self.core.state.phase in ("MOVING", "BRAKING"):',
        'if self.core.state.phase == "MOVING":',
        [L + "test_link_doc.py", L + "test_link_stops.py"],
    ),
    (
        "creep lost: SPEED 0 stands still",
        M,
        "return max(speed, self.config.creep_fraction), accel, mode or self._staged_mode",
        "return speed, accel, mode or self._staged_mode",
        [L + "test_link_doc.py", L + "test_link_motion.py"],
    ),
    (
        "LINEAR limit check off by one sample",
        K,
        "    outside = (q_path < lo - 1e-9) | (q_path > hi + 1e-9)\n    if np.any(outside):",
        "    outside = (q_path[:-1] < lo - 1e-9) | (q_path[:-1] > hi + 1e-9)\n    if np.any(outside):",
        ["tests/robot/test_kinematics.py"],
    ),
]


def run(
    name: str, path: str, old: str | list[Edit], new: str | None, tests: list[str] | None
) -> tuple[int, list[str]]:
    """Apply one bug, run its tests (-x), restore; returns (exit code, failing tests)."""
    f = ROOT / path
    src = f.read_text()
    pairs = old if isinstance(old, list) else [(old, new or "")]
    mutated = src
    for o, n in pairs:
        assert mutated.count(o) == 1, (name, mutated.count(o))
        mutated = mutated.replace(o, n)
    f.write_text(mutated)
    try:
        cmd = [
            str(ROOT / ".venv/bin/pytest"),
            "-q",
            "-x",
            "-p",
            "no:cacheprovider",
            "-p",
            "no:randomly",
            "--no-header",
            "-rN",
        ]
        if tests is None:
            cmd += [L + "test_link_faults.py::test_watchdog_counts_from_the_reply_not_the_request"]
        else:
            cmd += tests
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
        heads = [ln.strip("_ ").strip() for ln in r.stdout.splitlines() if ln.startswith("____")]
        return r.returncode, heads[:2]
    finally:
        f.write_text(src)


def main(only: list[str]) -> None:
    for i, bug in enumerate(BUGS):
        if only and str(i) not in only:
            continue
        rc, heads = run(*bug)
        print(json.dumps({"bug": bug[0], "caught": rc != 0, "by": heads}), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
