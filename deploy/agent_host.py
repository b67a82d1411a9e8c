"""The agent host: one interpreter that has imported the firmware and forks one child per agent.

A fresh interpreter per agent spends about 0.1-0.15 s of CPU importing numpy and zenoh before it
opens its session; 32 of them on 2 cores make most of a run's cold start. The launcher instead
starts this process once (spawn semantics: `python -m deploy.agent_host`, in the run's process
group), and it imports everything an agent needs (numpy, zenoh, agent_fw, bus) but opens NO
Zenoh session and starts no thread of its own, so a fork of it is as clean as a fresh process
(a process may fork only before it opens a Zenoh session: the session's runtime threads do not
survive a fork). Each forked child then runs exactly what
`python -m agent_fw ARGV` runs (`agent_fw.main.main(ARGV)`) and opens its own session.

Protocol, one JSON object per line; the launcher writes requests on our stdin, we answer on
our stdout (our stderr is the host's log):

    -> {"op": "start", "tag": T, "argv": [...], "log": PATH}
    <- {"event": "started", "tag": T, "pid": PID}     or {"event": "error", "tag": T, "error": ...}
    <- {"event": "exited", "pid": PID, "returncode": CODE}   (CODE as Popen's: -N for signal N)
    <- {"event": "ready", "pid": OUR_PID, "threads": N}      once, after the imports

We are the children's parent and their only reaper: every child's exit is reaped here (a pidfd
per child wakes the loop) and reported. The launcher signals children by PID directly. When our
stdin closes (the launcher is done, or died) or we get SIGTERM, we SIGTERM every child still
running, SIGKILL what is left after a grace period, reap them all and exit.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import os
import selectors
import signal
import sys
import time
import traceback

# OpenBLAS would otherwise start a worker thread at numpy's import; the host must have none
# (the agents' 2x3 products never use BLAS threads anyway).
os.environ["OPENBLAS_NUM_THREADS"] = "1"

# Imported once, here, so that every fork has them (numpy through agent_fw, zenoh through bus:
# only bus/ imports zenoh).
import agent_fw.main  # noqa: E402
import bus.session  # noqa: E402, F401

logger = logging.getLogger(__name__)

STOP_GRACE = 5.0  # [s] after SIGTERM to our children before SIGKILL
REAP_POLL = 0.2  # [s] the loop also sweeps for exited children this often


def thread_count() -> int:
    """OS threads of this process (the fork-safety check: must be 1 before any fork)."""
    return len(os.listdir("/proc/self/task"))


def run_child(argv: list[str], log: str) -> None:
    """In the forked child: become `python -m agent_fw ARGV` with output to log. Never returns."""
    code = 1
    try:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # as in a fresh interpreter
        signal.signal(signal.SIGINT, signal.default_int_handler)
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        os.closerange(3, os.sysconf("SC_OPEN_MAX"))  # the host's pipes, epoll and pidfds
        try:
            code = agent_fw.main.main(argv)
        except SystemExit as exc:  # argparse errors, as `python -m` would exit with them
            if exc.code is None or isinstance(exc.code, int):
                code = exc.code or 0
            else:
                print(exc.code, file=sys.stderr)
                code = 1
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        with contextlib.suppress(BaseException):
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code if isinstance(code, int) else 1)


class Host:
    """The host's single-threaded loop: requests in, forks, exits reaped and reported."""

    def __init__(self) -> None:
        self.children: dict[int, int] = {}  # pid -> pidfd (or -1)
        self.selector = selectors.DefaultSelector()
        self.buffer = b""
        self.stopping = False
        self.out_ok = True

    def send(self, msg: dict) -> None:
        data = (json.dumps(msg) + "\n").encode()
        try:
            while data:
                data = data[os.write(1, data) :]
        except OSError:  # the launcher is gone; keep reaping, then exit
            self.out_ok = False
            self.stopping = True

    def start(self, req: dict) -> None:
        tag = req.get("tag")
        try:
            argv, log = [str(a) for a in req["argv"]], str(req["log"])
        except (KeyError, TypeError) as exc:
            self.send({"event": "error", "tag": tag, "error": f"bad request: {exc!r}"})
            return
        threads = thread_count()
        if threads != 1:  # a fork would copy another thread's locks, not the thread
            self.send({"event": "error", "tag": tag, "error": f"host has {threads} threads"})
            return
        try:
            pid = os.fork()
        except OSError as exc:
            self.send({"event": "error", "tag": tag, "error": f"fork failed: {exc}"})
            return
        if pid == 0:
            run_child(argv, log)  # never returns
        pidfd = -1
        with contextlib.suppress(OSError, AttributeError):
            pidfd = os.pidfd_open(pid)
            self.selector.register(pidfd, selectors.EVENT_READ, pid)
        self.children[pid] = pidfd
        self.send({"event": "started", "tag": tag, "pid": pid})

    def reap(self) -> None:
        for pid in list(self.children):
            try:
                done, status = os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:
                done, status = pid, 255 << 8  # cannot happen: we are its only reaper
            if done == 0:
                continue
            pidfd = self.children.pop(pid)
            if pidfd >= 0:
                self.selector.unregister(pidfd)
                os.close(pidfd)
            self.send(
                {"event": "exited", "pid": pid, "returncode": os.waitstatus_to_exitcode(status)}
            )

    def read_requests(self) -> None:
        try:
            data = os.read(0, 65536)
        except OSError:
            data = b""
        if not data:
            self.stopping = True
            self.selector.unregister(0)
            return
        self.buffer += data
        *lines, self.buffer = self.buffer.split(b"\n")
        for line in lines:
            if not line.strip():
                continue
            try:
                req = json.loads(line)
            except ValueError:
                self.send({"event": "error", "tag": None, "error": f"bad line: {line[:80]!r}"})
                continue
            if req.get("op") == "start" and not self.stopping:
                self.start(req)
            else:
                self.send({"event": "error", "tag": req.get("tag"), "error": "unknown op"})

    def signal_all(self, sig: int) -> None:
        for pid in self.children:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)

    def run(self) -> int:
        self.selector.register(0, selectors.EVENT_READ, None)
        while not self.stopping:
            for key, _ in self.selector.select(REAP_POLL):
                if key.data is None:
                    self.read_requests()
            self.reap()
        # stdin closed or SIGTERM: stop every child still running, bounded, and reap them all.
        self.signal_all(signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE
        while self.children and time.monotonic() < deadline:
            self.selector.select(min(REAP_POLL, max(0.0, deadline - time.monotonic())))
            self.reap()
        if self.children:
            logger.warning("agent host: SIGKILL to %s", sorted(self.children))
            self.signal_all(signal.SIGKILL)
            deadline = time.monotonic() + 2.0
            while self.children and time.monotonic() < deadline:
                self.selector.select(0.05)
                self.reap()
        return 0 if not self.children else 1


def main() -> int:
    logging.basicConfig(level=logging.WARNING)
    host = Host()

    def on_term(_signum: int, _frame: object) -> None:
        host.stopping = True  # the loop sees it within REAP_POLL

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the launcher's to handle
    gc.freeze()  # keep the imported objects out of the children's collections (less copying)
    host.send({"event": "ready", "pid": os.getpid(), "threads": thread_count()})
    return host.run()


if __name__ == "__main__":
    sys.exit(main())
