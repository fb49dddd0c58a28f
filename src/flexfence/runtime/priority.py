"""Real-time scheduling for the threads of the reaction path, where the system permits it.

On a machine that also runs other work, a thread that is ready to run still waits for
a core: in live runs on the 2-core development machine under load, perception of a
frame spent a p99 of 14-17 ms *runnable but not running* (wall time less its CPU time),
more than the whole 10 ms budget of the program reaction time. A thread under the
Linux ``SCHED_FIFO`` policy runs as soon as it is ready, ahead of every ordinary
thread of the machine (docs/runtime.md, "Scheduling").

:func:`request_realtime` puts the *calling* thread under ``SCHED_FIFO`` at a modest
priority (below the kernel's interrupt threads, 50). It needs the privilege
(``CAP_SYS_NICE``, root, or an ``RLIMIT_RTPRIO`` of at least the priority); without it,
or off Linux, the thread stays as it was and the function says so by returning None.
The kernel's real-time throttling (``sched_rt_runtime_us``, 95 % by default) keeps a
runaway real-time thread from taking a core entirely.
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)

_refusal_logged = threading.Event()


def request_realtime(priority: int) -> int | None:
    """Run the calling thread under ``SCHED_FIFO`` at ``priority`` (1..99).

    Returns ``priority`` when granted, None when the system refused or has no such
    policy (logged once per process at WARNING: the fence then runs with ordinary
    scheduling, and its reaction time depends on the machine's load).
    """
    if not 1 <= priority <= 99:
        raise ValueError(f"real-time priority must be in 1..99, got {priority}")
    setter = getattr(os, "sched_setscheduler", None)
    policy = getattr(os, "SCHED_FIFO", None)
    if setter is None or policy is None:
        _refused("this system has no SCHED_FIFO")
        return None
    try:
        # pid 0: the calling thread (Linux schedules threads, not processes).
        setter(0, policy, os.sched_param(priority))
    except OSError as exc:
        _refused(exc.strerror or str(exc))
        return None
    return priority


def _refused(why: str) -> None:
    if not _refusal_logged.is_set():
        _refusal_logged.set()
        log.warning(
            "real-time scheduling refused (%s): the runtime's threads run with ordinary "
            "scheduling, so the machine's other load adds to the reaction time",
            why,
        )


def current_policy() -> str:
    """The calling thread's scheduling policy and priority, e.g. ``"SCHED_FIFO 10"``."""
    getter = getattr(os, "sched_getscheduler", None)
    if getter is None:
        return "unknown"
    policy = getter(0)
    names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR") if hasattr(os, n)}
    name = names.get(policy, str(policy))
    if name in ("SCHED_FIFO", "SCHED_RR"):
        return f"{name} {os.sched_getparam(0).sched_priority}"
    return name
