"""Agents on other "hosts" joined through a Zenoh router, in network namespaces.

Namespaces joined by veth pairs stand for hosts. First: the plant listens on host A's address;
host B runs `eciton router`, connected to the plant, and its agents connect to that local router
only. Second, secured: host A runs the plant (with the run's secrets) and a router that listens
with TLS on A's addresses; the agents of hosts B and C log in to it over TLS with their own
credentials; cutting B's link drives B's agents to failsafe and the plant drops them (1 s
lease), healing it brings them back, and the run converges. Needs root and iproute2 (as on this
project's machines and CI); skipped otherwise. The namespaces and every process are removed at
the end, also on failure.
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
            "--insecure",  # this layout's links are plain tcp/ (the secured one is below)
            log="plant",
        )
        start(
            ns_b,
            "-m",
            "deploy.router",
            "--listen",
            router_ep,
            "--connect",
            plant_ep,
            "--insecure",
            log="router",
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
        end_all(procs)
    summary = json.loads(summary_file.read_text())
    assert sorted(summary["agents_seen"]) == ["h0", "h1"]
    assert summary["converged"], summary
    np.testing.assert_allclose(summary["final_pose"], [1.0, 1.0, 1.0], atol=0.02)
    assert read_record(record).complete
    assert not [p.pid for p in procs if pid_alive(p.pid)]


ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def star_hosts():
    """Host A joined to hosts B and C by one veth pair each."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2")
    tag = f"{os.getpid() % 10000}"
    names = {h: f"es{h}{tag}" for h in "abc"}
    subnet = 100 + os.getpid() % 100
    if _ip("netns", "add", names["a"]).returncode != 0:
        pytest.skip("cannot create network namespaces here")
    try:
        hosts = {}
        for h, net in (("b", 78), ("c", 79)):
            assert _ip("netns", "add", names[h]).returncode == 0
            a_end, h_end = f"v{h}a{tag}", f"v{h}{h}{tag}"
            addr_a, addr_h = f"10.{subnet}.{net}.1", f"10.{subnet}.{net}.2"
            for cmd in (
                ["link", "add", a_end, "type", "veth", "peer", "name", h_end],
                ["link", "set", a_end, "netns", names["a"]],
                ["link", "set", h_end, "netns", names[h]],
                ["-n", names["a"], "addr", "add", f"{addr_a}/24", "dev", a_end],
                ["-n", names[h], "addr", "add", f"{addr_h}/24", "dev", h_end],
                ["-n", names["a"], "link", "set", a_end, "up"],
                ["-n", names[h], "link", "set", h_end, "up"],
                ["-n", names[h], "link", "set", "lo", "up"],
            ):
                result = _ip(*cmd)
                assert result.returncode == 0, (cmd, result.stderr)
            hosts[h] = {"ns": names[h], "router_addr": addr_a, "link": h_end}
        assert _ip("-n", names["a"], "link", "set", "lo", "up").returncode == 0
        hosts["a"] = {"ns": names["a"]}
        yield hosts
    finally:
        for name in names.values():
            _ip("netns", "del", name)


def end_all(procs: list[subprocess.Popen]) -> None:
    """SIGTERM every process still running, then wait for each (bounded), SIGKILL on timeout."""
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    for proc in procs:
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _wait_for(pred, timeout: float) -> bool:
    """Poll a condition on files another process writes (no event to wait on across netns)."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


def test_a_secured_run_over_tls_survives_a_cut_link(star_hosts, tmp_path: Path):
    from bus.security import RunSecrets

    hosts = star_hosts
    run = unique_run("netsec")
    certs = tmp_path / "certs"
    sans = [f"IP:{hosts[h]['router_addr']}" for h in "bc"]
    subprocess.run(
        ["bash", str(ROOT / "deploy" / "make_certs.sh"), str(certs), *sans],
        check=True, timeout=60, capture_output=True,
    )  # fmt: skip
    ids = {"b": ["b0", "b1"], "c": ["c0", "c1"]}
    secrets = RunSecrets.create(tmp_path / "secrets", [*ids["b"], *ids["c"]])
    record, summary_file = tmp_path / "run.mcap", tmp_path / "summary.json"
    py = sys.executable
    procs: list[subprocess.Popen] = []

    def start(ns: str, *argv: str, log: str) -> subprocess.Popen:
        with open(tmp_path / f"{log}.log", "wb") as out:
            proc = subprocess.Popen(
                ["ip", "netns", "exec", ns, py, *argv],
                stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            )  # fmt: skip
        procs.append(proc)
        return proc

    def log(name: str) -> str:
        return (tmp_path / f"{name}.log").read_text(errors="replace")

    tls = ["--tls-cert", str(certs / "server.pem"), "--tls-key", str(certs / "server.key")]
    router_eps = {h: f"tls/{hosts[h]['router_addr']}:7448" for h in "bc"}
    try:
        plant = start(
            hosts["a"]["ns"], "-m", "plant", "--run", run, "--listen", "tcp/127.0.0.1:7447",
            "--secrets", str(secrets.directory), "--record", str(record),
            "--summary-out", str(summary_file), "--agents", "4", "--duration", "12",
            "--no-end-on-settle", "--stale-timeout", "0.1", log="plant",
        )  # fmt: skip
        start(
            hosts["a"]["ns"], "-m", "deploy.router", "--run", run,
            "--secrets", str(secrets.directory), "--listen", router_eps["b"],
            "--listen", router_eps["c"], "--connect", "tcp/127.0.0.1:7447",
            *tls, log="router",
        )  # fmt: skip
        # The agents' 1 s lease is what the router judges their silence by. The router's own
        # link to the plant keeps Zenoh's default lease: while B is cut off, the router's
        # forwarding to C stalls too (C's forces go stale for about a second), and with a
        # 1 s lease on that link the plant would drop C's agents with B's.
        for h in "bc":
            for k, agent_id in enumerate(ids[h]):
                angle = {"b": 0.0, "c": 180.0}[h] + 90.0 * k
                start(
                    hosts[h]["ns"], "-m", "agent_fw", "--run", run, "--id", agent_id,
                    "--angle", repr(angle), "--connect", router_eps[h],
                    "--credentials", str(secrets.credentials(agent_id)),
                    "--tls-ca", str(certs / "ca.pem"), "--lease-ms", "1000",
                    log=f"agent-{agent_id}",
                )  # fmt: skip
        assert _wait_for(lambda: record.exists() and record.stat().st_size > 4096, 30), log("plant")
        cut = _ip("-n", hosts["b"]["ns"], "link", "set", hosts["b"]["link"], "down")
        assert cut.returncode == 0, cut.stderr
        _wait_for(lambda: False, 5.0)  # the link stays cut for 5 s
        heal = _ip("-n", hosts["b"]["ns"], "link", "set", hosts["b"]["link"], "up")
        assert heal.returncode == 0, heal.stderr
        plant.wait(timeout=60)
        assert plant.returncode == 0, log("plant")
    finally:
        end_all(procs)
    summary = json.loads(summary_file.read_text())
    events = read_record(record).events

    def who(*kinds: str) -> set[str]:
        return {e["agent_id"] for e in events if e["kind"] in kinds}

    rejoined = {e["agent_id"] for e in events if e["kind"] == "join" and e["detail"] == "rejoined"}
    print("netns events:", [(e["kind"], e["agent_id"], round(e["t"], 2)) for e in events])
    # The plant dropped B's agents: by their lease (leave) or, where the router had not yet
    # noticed, by the staleness of their forces; C's agents were never dropped as gone.
    assert set(ids["b"]) <= who("leave", "stale"), events
    assert set(ids["b"]) & who("leave"), events  # at least one by the 1 s lease
    assert not set(ids["c"]) & who("leave"), events
    assert set(ids["b"]) <= rejoined | who("recovered"), events  # healing brought them back
    for agent_id in ids["b"]:
        status = json.loads(log(f"agent-{agent_id}").strip().splitlines()[-1])
        assert status["failsafe_entries"] >= 1, status
    assert summary["converged"], summary
    np.testing.assert_allclose(summary["final_pose"], [1.0, 1.0, 1.0], atol=0.02)
    assert not [p.pid for p in procs if pid_alive(p.pid)]
