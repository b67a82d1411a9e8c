"""Agents on another "host" joined through a Zenoh router, in network namespaces.

Two namespaces joined by a veth pair stand for two hosts: the plant listens on host A's
address; host B runs `eciton router`, connected to the plant, and its agents connect to that
local router only. Needs root and iproute2 (as on this project's machines and CI); skipped
otherwise. The namespaces and every process are removed at the end, also on failure.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plant.model import rim_points
from plant.record import read_record
from tests.integration.conftest import pid_alive, unique_run

pytestmark = pytest.mark.timeout(120)


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


@pytest.fixture
def two_hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2")
    tag = f"{os.getpid() % 10000}"
    ns_a, ns_b = f"eca{tag}", f"ecb{tag}"
    subnet = 100 + os.getpid() % 100
    addr_a, addr_b = f"10.{subnet}.77.1", f"10.{subnet}.77.2"
    if _ip("netns", "add", ns_a).returncode != 0:
        pytest.skip("cannot create network namespaces here")
    try:
        assert _ip("netns", "add", ns_b).returncode == 0
        for cmd in (
            ["link", "add", f"va{tag}", "type", "veth", "peer", "name", f"vb{tag}"],
            ["link", "set", f"va{tag}", "netns", ns_a],
            ["link", "set", f"vb{tag}", "netns", ns_b],
            ["-n", ns_a, "addr", "add", f"{addr_a}/24", "dev", f"va{tag}"],
            ["-n", ns_b, "addr", "add", f"{addr_b}/24", "dev", f"vb{tag}"],
            ["-n", ns_a, "link", "set", f"va{tag}", "up"],
            ["-n", ns_b, "link", "set", f"vb{tag}", "up"],
            ["-n", ns_a, "link", "set", "lo", "up"],
            ["-n", ns_b, "link", "set", "lo", "up"],
        ):
            result = _ip(*cmd)
            assert result.returncode == 0, (cmd, result.stderr)
        yield (ns_a, addr_a), (ns_b, addr_b)
    finally:
        _ip("netns", "del", ns_a)
        _ip("netns", "del", ns_b)


def test_agents_on_another_host_through_a_router(two_hosts, tmp_path: Path):
    (ns_a, addr_a), (ns_b, addr_b) = two_hosts
    run = unique_run("multi")
    record = tmp_path / "run.mcap"
    summary_file = tmp_path / "summary.json"
    plant_ep, router_ep = f"tcp/{addr_a}:7447", f"tcp/{addr_b}:7448"
    py = sys.executable
    procs: list[subprocess.Popen] = []

    def start(ns: str, *argv: str, log: str) -> subprocess.Popen:
        with open(tmp_path / f"{log}.log", "wb") as out:
            proc = subprocess.Popen(
                ["ip", "netns", "exec", ns, py, *argv],
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
        procs.append(proc)
        return proc

    try:
        plant = start(
            ns_a,
            "-m",
            "plant",
            "--run",
            run,
            "--listen",
            plant_ep,
            "--record",
            str(record),
            "--summary-out",
            str(summary_file),
            "--agents",
            "2",
            "--duration",
            "20",
            log="plant",
        )
        start(
            ns_b, "-m", "deploy.router", "--listen", router_ep, "--connect", plant_ep, log="router"
        )
        for i, (x, y) in enumerate(rim_points([0.0, 180.0], 0.2)):
            start(
                ns_b,
                "-m",
                "agent_fw",
                "--run",
                run,
                "--id",
                f"h{i}",
                f"--r={float(x)!r},{float(y)!r}",
                "--connect",
                router_ep,
                log=f"agent-{i}",
            )
        plant.wait(timeout=90)
        assert plant.returncode == 0, (tmp_path / "plant.log").read_text()
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
    summary = json.loads(summary_file.read_text())
    assert sorted(summary["agents_seen"]) == ["h0", "h1"]
    assert summary["converged"], summary
    np.testing.assert_allclose(summary["final_pose"], [1.0, 1.0, 1.0], atol=0.02)
    assert read_record(record).complete
    assert not [p.pid for p in procs if pid_alive(p.pid)]
