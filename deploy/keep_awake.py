"""`python -m deploy.keep_awake CPU`: keep one CPU from going idle while a run lasts.

On a virtual machine whose guest does not poll before halting an idle vCPU (Firecracker-style
VMs boot with ``haltpoll.guest_halt_poll_ns=0``; see /proc/cmdline), every message that wakes a
process on an idle vCPU first waits for the host to schedule that vCPU again. A lockstep tick
with a few agents is a chain of such wake-ups (plant -> agents -> plant), so the chain runs
mostly on idle vCPUs and each link pays that price. This process is the user-space stand-in for
guest halt polling: a busy loop pinned to one CPU under ``SCHED_IDLE``, the Linux policy that
runs a task only when nothing else on that CPU wants to run and gives the CPU up at once when
something does. The CPU never halts, so a wake-up on it is only a context switch.

It costs a whole CPU of power for as long as it runs and it helps only while CPUs would
otherwise sit idle. Measured on a 2-core VM (this machine is noisy; the gain was larger when
the machine was busier): lockstep with 1 agent process ran 1.1-2.3x faster with it and with 4
1.05-1.45x, with 16 and 64 10-25 % slower (`eciton bench lockstep --keep-cpus-awake`); since
Zenoh runs on one runtime per process (one wake-up less per message), 1.7x with 1 agent process
and no gain with 4 (22.2 -> 21.4x, one run); in real
time 4 agents' latency p50 fell from 0.6-0.8 to about 0.5 ms while 32 agents lost 5 points of
fresh ticks (`eciton bench runtime --keep-cpus-awake`). Hence opt-in: `eciton run
--keep-cpus-awake` starts one per CPU the run may use and stops them with the run. Should the
launcher die without stopping it, it notices that its parent is gone (it is re-parented) within
about 20 ms and exits.
"""

from __future__ import annotations

import argparse
import os
import sys

SPIN_CHUNK = 200_000  # loop iterations between two looks at the parent (~5-20 ms)


def keep_awake(cpu: int) -> int:
    """Spin on ``cpu`` under SCHED_IDLE until the parent process is gone."""
    parent = os.getppid()
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    while os.getppid() == parent:
        for _ in range(SPIN_CHUNK):
            pass
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m deploy.keep_awake",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("cpu", type=int, help="the CPU to keep awake (one this process may use)")
    args = parser.parse_args(argv)
    allowed = sorted(os.sched_getaffinity(0))
    if args.cpu not in allowed:
        parser.error(f"CPU {args.cpu} is not one this process may run on: {allowed}")
    return keep_awake(args.cpu)


if __name__ == "__main__":
    sys.exit(main())
