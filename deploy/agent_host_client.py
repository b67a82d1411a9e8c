"""The launcher's side of the agent host (deploy/agent_host.py): start it, ask it to fork agents,
stop it; ``HostedAgent`` is the Popen-like handle on one agent it forked.

A hosted agent is the host's child: the host reaps it and reports its exit code over its
stdout, which a reader thread here turns into the handle's returncode; signals go to the
agent's PID directly. If the host dies first, a handle notices through /proc and reports
``LOST_EXIT_CODE``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import IO, Any

logger = logging.getLogger(__name__)

HOST_READY_TIMEOUT = 20.0  # [s] for the agent host's imports
HOST_REPLY_TIMEOUT = 10.0  # [s] for the agent host to answer a start request
LOST_EXIT_CODE = 255  # returncode of a hosted agent whose host died before reporting its exit


def _pid_alive(pid: int) -> bool:
    """True if pid exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


class HostedAgent:
    """A Popen-like handle on one agent forked by the agent host (the host reaps it)."""

    def __init__(self, pid: int, args: list[str], host: AgentHost) -> None:
        self.pid = pid
        self.args = args
        self.returncode: int | None = None
        self._host = host
        self._exited = threading.Event()

    def _set_exit(self, code: int) -> None:
        self.returncode = code
        self._exited.set()

    def poll(self) -> int | None:
        if self.returncode is None and self._host.lost and not _pid_alive(self.pid):
            self._set_exit(LOST_EXIT_CODE)  # orphaned when the host died; init reaped it
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            left = 0.05 if deadline is None else min(0.05, deadline - time.monotonic())
            if left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            self._exited.wait(left)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class AgentHost:
    """The launcher's side of deploy/agent_host.py: start it, ask it to fork agents, stop it.

    A reader thread turns the host's answers into HostedAgent handles and their exit codes.
    Requests are pipelined: start_many() writes them all, then collects the PIDs.
    """

    def __init__(
        self, python: str, log: IO[bytes], process_group: int, env: dict[str, str] | None = None
    ) -> None:
        self.proc = subprocess.Popen(
            [python, "-m", "deploy.agent_host"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=log,
            process_group=process_group,
            env=env,
        )
        self.lost = False  # the host's stdout ended: it exited (or closed it)
        self.ready = threading.Event()
        self.info: dict[str, Any] = {}
        self._cond = threading.Condition()
        self._replies: dict[int, dict[str, Any]] = {}
        self._handles: dict[int, HostedAgent] = {}
        self._args: dict[int, list[str]] = {}
        self._next_tag = 0
        self._write_lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, name="agent-host-reader", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                logger.warning("agent host: bad line %r", line[:80])
                continue
            event = msg.get("event")
            with self._cond:
                if event == "ready":
                    self.info = msg
                    self.ready.set()
                elif event == "started":
                    tag = msg["tag"]
                    handle = HostedAgent(int(msg["pid"]), self._args.pop(tag, []), self)
                    self._handles[handle.pid] = handle
                    self._replies[tag] = {"handle": handle}
                elif event == "exited":
                    handle = self._handles.get(int(msg["pid"]))
                    if handle is not None:
                        handle._set_exit(int(msg["returncode"]))
                elif event == "error":
                    logger.warning("agent host: %s", msg.get("error"))
                    if msg.get("tag") is not None:
                        self._replies[msg["tag"]] = {"error": msg.get("error")}
                self._cond.notify_all()
        with self._cond:
            self.lost = True
            self.ready.set()
            self._cond.notify_all()
        for handle in list(self._handles.values()):
            handle._exited.set()  # wake waiters: poll() now checks the PID itself

    def await_ready(self, timeout: float = HOST_READY_TIMEOUT) -> bool:
        return self.ready.wait(timeout) and not self.lost

    def start_many(self, requests: list[tuple[list[str], Path]]) -> list[HostedAgent | str]:
        """Fork one agent per (argv for agent_fw.main, log path); a handle or an error each."""
        if not self.await_ready():
            return ["the agent host did not come up"] * len(requests)
        tags = []
        lines = []
        with self._cond:
            for argv, log in requests:
                tag, self._next_tag = self._next_tag, self._next_tag + 1
                self._args[tag] = argv
                tags.append(tag)
                lines.append(json.dumps({"op": "start", "tag": tag, "argv": argv, "log": str(log)}))
        try:
            with self._write_lock:
                assert self.proc.stdin is not None
                self.proc.stdin.write(("\n".join(lines) + "\n").encode())
                self.proc.stdin.flush()
        except (OSError, ValueError) as exc:
            return [f"cannot write to the agent host: {exc}"] * len(requests)
        out: list[HostedAgent | str] = []
        deadline = time.monotonic() + HOST_REPLY_TIMEOUT
        with self._cond:
            for tag in tags:
                while tag not in self._replies and not self.lost:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                reply = self._replies.pop(tag, None)
                if reply is None:
                    out.append("the agent host did not answer")
                else:
                    out.append(reply.get("handle") or str(reply.get("error")))
        return out

    def close(self, timeout: float) -> None:
        """Close the host's stdin (it stops and reaps any agent left) and wait for it, bounded."""
        with self._write_lock, contextlib.suppress(OSError):
            assert self.proc.stdin is not None
            self.proc.stdin.close()
        if not wait_for_exit(self.proc, timeout):
            logger.warning("agent host pid %d did not exit; killing it", self.proc.pid)
            self.proc.kill()
            wait_for_exit(self.proc, 2.0)
        self._reader.join(timeout=2.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def wait_for_exit(proc: subprocess.Popen | HostedAgent, timeout: float) -> bool:
    """Wait at most ``timeout`` s for ``proc`` to exit; True if it did."""
    try:
        proc.wait(timeout=timeout)
        return True
    except subprocess.TimeoutExpired:
        return False
