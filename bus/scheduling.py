"""Real-time scheduling of an Eciton process: SCHED_FIFO for a firmware's fixed-rate loop.

Robot firmware runs its control loop at a real-time priority (an RTOS task; on Linux, PX4's
work queues and ros2_control's update loop run SCHED_FIFO). Under Linux's default time-sharing
a woken agent waits in the run queue behind every other busy process, so with one process per
agent on a loaded machine a tick can be late by milliseconds. With `--rt-priority P` an agent
process runs SCHED_FIFO at P and the plant at P + 1 (the object's physics is the world, never
preempted by a firmware), each woken as soon as its message or deadline comes.

Set at boot, before the process opens its Zenoh session: a thread inherits its creator's
policy, so Zenoh's threads started afterwards run at the same priority (a process started by
one inherits it too: the plant's record writer). Linux keeps 5 % of every second for
time-shared work (`/proc/sys/kernel/sched_rt_runtime_us`), so a runaway real-time loop cannot
take the machine. It needs root, CAP_SYS_NICE or an rtprio limit (`ulimit -r`) of at least P.

This lives in bus/ because bus/ is the layer every Eciton process shares; it knows no physics
and no Zenoh.
"""

from __future__ import annotations

import os
import resource

MIN_PRIORITY = 1
MAX_PRIORITY = 98  # the plant runs one above the agents, and 99 is the kernel's own maximum
CAP_SYS_NICE = 23  # bit in /proc/self/status CapEff


class SchedulingError(ValueError):
    """The process may not (or cannot) run at the real-time priority asked for."""


def check_priority(priority: int) -> int:
    """priority if it is a usable agent priority (0: time-sharing), else SchedulingError."""
    if isinstance(priority, bool) or not isinstance(priority, int):
        raise SchedulingError(f"a real-time priority is an integer, got {priority!r}")
    if priority != 0 and not MIN_PRIORITY <= priority <= MAX_PRIORITY:
        raise SchedulingError(
            f"real-time priority must be 0 (off) or {MIN_PRIORITY}..{MAX_PRIORITY}, got {priority}"
        )
    return priority


def _has_cap_sys_nice() -> bool:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> CAP_SYS_NICE & 1)
    except OSError:
        pass
    return False


def realtime_permitted(priority: int) -> bool:
    """Whether this process may set SCHED_FIFO at priority (without trying it)."""
    if not hasattr(os, "SCHED_FIFO"):
        return False
    soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return _has_cap_sys_nice() or soft == resource.RLIM_INFINITY or soft >= priority


def not_permitted_message(priority: int) -> str:
    soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    limit = "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
    return (
        f"real-time priority {priority} is not permitted here (no CAP_SYS_NICE, rtprio limit "
        f"{limit}): run as root, grant an rtprio limit (`ulimit -r {priority}`, or "
        f"/etc/security/limits.conf), or leave --rt-priority at 0 for time-sharing"
    )


def set_realtime_priority(priority: int) -> None:
    """Run this thread, and every thread or process it starts from now on, SCHED_FIFO at priority.

    priority 0 leaves the scheduling as it is. Call it first thing at boot, before any thread is
    started. SchedulingError, with what to do, when it is not permitted.
    """
    if isinstance(priority, bool) or not isinstance(priority, int) or not 0 <= priority <= 99:
        raise SchedulingError(f"a real-time priority is an integer in 0..99, got {priority!r}")
    if priority == 0:
        return
    if not hasattr(os, "SCHED_FIFO"):
        raise SchedulingError("real-time scheduling (SCHED_FIFO) needs Linux")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as exc:
        raise SchedulingError(not_permitted_message(priority)) from exc
    except OSError as exc:  # EINVAL: priority out of the kernel's range
        raise SchedulingError(f"cannot run at real-time priority {priority}: {exc}") from exc


def current_scheduling(tid: int = 0) -> tuple[str, int]:
    """(policy name, priority) of a thread or process: ("SCHED_FIFO", 10), ("SCHED_OTHER", 0)."""
    policy = os.sched_getscheduler(tid)
    names = {
        getattr(os, n): n
        for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
        if hasattr(os, n)
    }
    return names.get(policy, str(policy)), os.sched_getparam(tid).sched_priority
