"""`python -m deploy.bench.keep_awake CPU`: keep one CPU from going idle while a run lasts.

On a virtual machine whose guest does not poll before halting an idle vCPU (Firecracker-style
VMs boot with ``haltpoll.guest_halt_poll_ns=0``; see /proc/cmdline), every message that wakes a
process on an idle vCPU first waits for the host to schedule that vCPU again. A lockstep tick
with a few agents is a chain of such wake-ups (plant -> agents -> plant), so the chain runs
mostly on idle vCPUs and each link pays that price. This process is the user-space stand-in for
guest halt polling: a busy loop pinned to one CPU under ``SCHED_IDLE``, the Linux policy that
runs a task only when nothing else on that CPU wants to run and gives the CPU up at once when
something does. The CPU never halts, so a wake-up on it is only a context switch.

It costs a whole CPU of power for as long as it runs and helps only while CPUs would otherwise
sit idle, so it is a bench option (`eciton bench lockstep|runtime --keep-cpus-awake`), started
as one side process per CPU (`side_processes`, see deploy/launcher.py's extension point).

It never outlives its parent: it asks the kernel for SIGKILL when the parent dies
(prctl(PR_SET_PDEATHSIG)), and, should that be unavailable, it also compares os.getppid() with
the parent's PID (``--parent``, by default the parent at start) between chunks of its loop.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import os
import signal
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from deploy.launcher import SideProcess

SPIN_CHUNK = 200_000  # loop iterations between two looks at the parent
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent: int) -> bool:
    """Ask for SIGKILL when the parent dies; True if the parent is still ``parent``.

    Checked after the prctl call, so a parent that died before it is noticed too.
    """
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass  # no prctl: the loop's getppid() check remains
    return os.getppid() == parent


def keep_awake(cpu: int, parent: int | None = None) -> int:
    """Spin on ``cpu`` under SCHED_IDLE until the parent process is gone."""
    parent = os.getppid() if parent is None else parent
    if not die_with_parent(parent):
        return 0
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    while os.getppid() == parent:
        for _ in range(SPIN_CHUNK):
            pass
    return 0


def side_processes(python: str = sys.executable) -> tuple[SideProcess, ...]:
    """One spinner per CPU this process may use, as the launcher's side processes.

    Start the launcher from the thread that keeps running it: the kernel's parent-death signal
    follows the thread that started the child, not the whole process.
    """
    from deploy.launcher import SideProcess  # here: the spinner itself needs none of the bus

    parent = str(os.getpid())  # the launcher runs in this process
    return tuple(
        SideProcess(
            f"keep-awake-cpu{cpu}",
            (python, "-m", "deploy.bench.keep_awake", str(cpu), "--parent", parent),
        )
        for cpu in sorted(os.sched_getaffinity(0))
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m deploy.bench.keep_awake",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("cpu", type=int, help="the CPU to keep awake (one this process may use)")
    parser.add_argument(
        "--parent",
        type=int,
        default=None,
        metavar="PID",
        help="exit when this process is no longer the parent (default: the parent at start)",
    )
    args = parser.parse_args(argv)
    allowed = sorted(os.sched_getaffinity(0))
    if args.cpu not in allowed:
        parser.error(f"CPU {args.cpu} is not one this process may run on: {allowed}")
    return keep_awake(args.cpu, args.parent)


if __name__ == "__main__":
    sys.exit(main())
