"""Planted bugs in the runtime's link-fault handling: each one applied, its test run, the
file restored. ``python tests/runtime/plant_link_bugs.py [index ...]`` prints one JSON line
per bug. Not collected by pytest (a tool, not a test); it edits files in place while it
runs, so do not edit or commit meanwhile.
"""

# ruff: noqa: E501  (the bugs are literal source lines; splitting them would hide what changes)

import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
T = "tests/runtime/test_link_faults.py::"
BUGS = [
    (
        "no reset of the sent goal on an external stop",
        "src/flexfence/runtime/control_loop.py",
        "                self._sent = None\n                self.external_stops += 1\n",
        "                self.external_stops += 1\n",
        T + "test_the_fence_resumes_after_a_monitor_releases_its_stop",
    ),
    (
        "a resumed goal leaves the stop believed held",
        "src/flexfence/runtime/control_loop.py",
        "        self._held = None\n        self._stopped = False\n        self.goals_sent += 1\n",
        "        self._held = None\n        self.goals_sent += 1\n",
        T + "test_a_resumed_goal_leaves_no_stop_believed_held",
    ),
    (
        "a changed reason republished",
        "src/flexfence/runtime/watchdog.py",
        "            if old is not None:\n",
        "            if old is not None and old.reason == reason:\n",
        T + "test_a_fault_whose_reason_changes_is_news_only_at_onset_and_clearance",
    ),
    (
        "link-down fault raised before the link exists",
        "src/flexfence/runtime/fence.py",
        "        self.link = RobotLinkStage(self.ctx, client, link_period_s)\n",
        "        if not client.is_connected:\n            self.supervisor.raise_fault('link', 'robot link down', clock.now())\n        self.link = RobotLinkStage(self.ctx, client, link_period_s)\n",
        T + "test_no_controller_at_start_keeps_the_robot_stopped_and_retries",
    ),
    (
        "no stale-state check",
        "src/flexfence/runtime/fence.py",
        "self.ctx, perception, self.link.state_for, self.link.check_frame_state",
        "self.ctx, perception, self.link.state_for, None",
        T + "test_a_frozen_then_dead_controller_is_one_quiet_link_fault_within_two_frame_periods",
    ),
    (
        "fence watchdog in the wrong unit",
        "src/flexfence/runtime/run.py",
        "return min(robot.watchdog_s, max(2.0 * cycle_s, 2.0 * frame_period_s))",
        "return min(robot.watchdog_s, max(2.0 * cycle_s, 2.0 * frame_period_s * 1000.0))",
        T + "test_the_fences_watchdog_is_two_of_its_frame_periods",
    ),
    (
        "a traceback per frame",
        "src/flexfence/runtime/stages.py",
        "            if onset:  # the traceback once per fault, not once per frame\n",
        "            if True:\n",
        T + "test_a_stage_that_keeps_raising_logs_one_traceback",
    ),
    (
        "no log limit",
        "src/flexfence/runtime/watchdog.py",
        "            if now - last < LOG_INTERVAL_S:",
        "            if now - last < 0.0:",
        T + "test_a_flapping_fault_logs_at_most_a_line_a_second",
    ),
]


def main(only: list[str]) -> None:
    for i, (name, path, old, new, test) in enumerate(BUGS):
        if only and str(i) not in only:
            continue
        f = ROOT / path
        src = f.read_text()
        assert src.count(old) == 1, name
        f.write_text(src.replace(old, new))
        try:
            cmd = [str(ROOT / ".venv/bin/pytest"), "-q", "-x", "-p", "no:cacheprovider", test]
            r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)
            print(json.dumps({"bug": name, "caught": r.returncode != 0}), flush=True)
        finally:
            f.write_text(src)


if __name__ == "__main__":
    main(sys.argv[1:])
