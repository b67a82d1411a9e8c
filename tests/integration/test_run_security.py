"""A secured run, end to end: it converges, its secrets stay private, attackers change nothing,
a hand-joined agent with a spare credential acts, and each mistake fails with a clear message.

The attacks are judged by the record: a lockstep run's record with the attacker beside it must
be bit-identical to the same run without it (no foreign force applied, every state the plant's,
no extra agent waited for).
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from bus.keys import RunKeys
from bus.messages import AgentForce, PlantEvent, PlantState
from bus.security import Credentials, RunSecrets, write_credentials_file
from bus.session import Bus, BusConfig, BusError
from plant.record import read_record
from tests.integration.conftest import pid_alive

ROOT = Path(__file__).resolve().parents[2]
LOCKSTEP = {
    "secure": True,
    "clock": "lockstep",
    "noise": 0.01,
    "seed": 3,
    "f_max": 3.0,
    "duration": 30.0,
}


def record_digest(path: Path) -> str:
    rec = read_record(path)
    h = hashlib.sha256()
    h.update(json.dumps(rec.states, sort_keys=True).encode())
    h.update(json.dumps([(f["seq"], f["agent_id"], f["f"]) for f in rec.forces]).encode())
    return h.hexdigest()


def client(endpoint: str, credentials: Path | None) -> Bus:
    return Bus(
        BusConfig(
            mode="client",
            connect=(endpoint,),
            credentials_file=None if credentials is None else str(credentials),
        )
    )


def test_a_secured_run_converges_and_keeps_its_secrets_private(make_spec, launch) -> None:
    launcher = launch(make_spec(prefix="sec", **LOCKSTEP))
    secrets = launcher.spec.secrets_dir
    passwords = [ln.split(":", 1)[1] for ln in (secrets / "users").read_text().splitlines()]
    argv = b"".join(Path(f"/proc/{p.pid}/cmdline").read_bytes() for p in launcher.children())
    summary = launcher.wait()
    assert summary["converged"], summary
    assert stat.S_IMODE(secrets.stat().st_mode) == 0o700
    files = [p for p in secrets.rglob("*") if p.is_file()]
    assert len(files) >= 4 + 4 + 3  # agents, plant/coordinator/monitor/router, spares
    assert {oct(stat.S_IMODE(p.stat().st_mode)) for p in files} == {oct(0o600)}
    for d in (p for p in secrets.rglob("*") if p.is_dir()):
        assert stat.S_IMODE(d.stat().st_mode) == 0o700, d
    logs = b"".join(p.read_bytes() for p in launcher.spec.run_dir.glob("*.log"))
    for password in passwords:
        assert password.encode() not in argv and password.encode() not in logs


def test_attacks_on_a_secured_lockstep_run_change_nothing(make_spec, launch) -> None:
    quiet = launch(make_spec(prefix="quiet", **LOCKSTEP))
    assert quiet.wait()["converged"]
    launcher = launch(make_spec(prefix="attacked", **LOCKSTEP))
    keys = RunKeys(launcher.spec.run)
    with pytest.raises(BusError):  # an outsider without credentials cannot even connect
        client(launcher.endpoint, None).close()
    spare = RunSecrets(launcher.spec.secrets_dir).claim_spare()
    stop = threading.Event()
    sent = [0]
    with client(launcher.endpoint, spare) as rogue:
        rogue.declare_token(keys.alive("a1"))  # a silent twin of a live agent
        rogue.declare_token(keys.alive("hand1"))  # an agent the plant would wait for

        def attack() -> None:
            seq = 0
            while not stop.is_set():
                seq += 1
                rogue.put(keys.force("a0"), AgentForce("a0", seq, (1e3, 1e3), 0.0))
                zero = (0.0, 0.0, 0.0)
                rogue.put(keys.state, PlantState(seq, 0.01 * seq, zero, zero, zero, zero))
                rogue.put(keys.events, PlantEvent(kind="end", t=0.0, detail="forged"))
                sent[0] += 1
                stop.wait(0.002)

        thread = threading.Thread(target=attack, daemon=True)
        thread.start()
        try:
            summary = launcher.wait(timeout=60)
        finally:
            stop.set()
            thread.join(timeout=5)
    assert sent[0] > 10, "the attacker never got going"
    assert summary["converged"], summary
    assert sorted(summary["agents_seen"]) == ["a0", "a1", "a2", "a3"]
    assert record_digest(launcher.spec.record_path) == record_digest(quiet.spec.record_path)


def test_a_hand_joined_agent_with_a_spare_credential_acts(make_spec, launch, tmp_path) -> None:
    spec = make_spec(
        prefix="hand", angles=(0.0, 180.0), duration=6.0, end_on_settle=False, secure=True
    )
    launcher = launch(spec)
    log = tmp_path / "hand.log"
    with open(log, "wb") as out:
        hand = subprocess.Popen(
            [sys.executable, "-m", "agent_fw", "--run", spec.run, "--runs-dir",
             str(spec.out_dir), "--angle", "90"],
            stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )  # fmt: skip
    try:
        summary = launcher.wait(timeout=60)
        hand.wait(timeout=10)
    finally:
        if hand.poll() is None:
            hand.kill()
            hand.wait(timeout=5)
    assert "hand0" in summary["agents_seen"], (summary, log.read_text())
    forces = [f for f in read_record(spec.record_path).forces if f["agent_id"] == "hand0"]
    assert any(abs(f["f"][0]) + abs(f["f"][1]) > 0.01 for f in forces), log.read_text()
    assert (spec.secrets_dir / "claimed" / "hand0.cred").exists()
    assert not (spec.secrets_dir / "spare" / "hand0.cred").exists()


# --- clear messages for each mistake ------------------------------------------------------


@pytest.fixture
def certs(tmp_path: Path) -> dict[str, Path]:
    out = {}
    for name in ("good", "other"):
        subprocess.run(
            ["bash", str(ROOT / "deploy" / "make_certs.sh"), str(tmp_path / name)],
            check=True, timeout=60, capture_output=True,
        )  # fmt: skip
        out[name] = tmp_path / name
    return out


def run_cli(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess:
    proc = subprocess.Popen(
        [sys.executable, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=5)
    assert not pid_alive(proc.pid)
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


@pytest.fixture
def tls_plant(tmp_path: Path, certs):
    """A secured TLS listener with a run's secrets (the plant's side of the checks)."""
    from bus.security import access_control
    from bus.session import free_loopback_port

    run = f"err-{os.getpid()}"
    secrets = RunSecrets.create(tmp_path / "secrets", ["a0", "a1"])
    endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    config = BusConfig(
        mode="router",
        listen=(endpoint,),
        users_file=str(secrets.users_file),
        access_control=access_control(RunKeys(run), secrets.roles()),
        tls_certificate=str(certs["good"] / "server.pem"),
        tls_private_key=str(certs["good"] / "server.key"),
    )
    with Bus(config) as plant:
        plant.declare_token(RunKeys(run).plant_alive)
        yield {"run": run, "endpoint": endpoint, "secrets": secrets, "certs": certs}


def agent_argv(p: dict, *extra: str) -> list[str]:
    return ["-m", "agent_fw", "--run", p["run"], "--angle", "0", "--connect", p["endpoint"],
            "--connect-timeout", "1", *extra]  # fmt: skip


def test_a_wrong_password_names_the_credentials_file(tls_plant, tmp_path: Path) -> None:
    wrong = write_credentials_file(tmp_path / "wrong.cred", Credentials("a0", "not-it"))
    ca = str(tls_plant["certs"]["good"] / "ca.pem")
    r = run_cli(*agent_argv(tls_plant, "--credentials", str(wrong), "--tls-ca", ca))
    assert r.returncode == 4, r.stderr
    assert f"check that it is up, that --credentials {wrong} is one of the run's" in r.stderr


def test_a_ca_that_did_not_sign_the_plant_names_the_ca(tls_plant) -> None:
    creds = tls_plant["secrets"].credentials("a0")
    other = str(tls_plant["certs"]["other"] / "ca.pem")
    r = run_cli(*agent_argv(tls_plant, "--credentials", str(creds), "--tls-ca", other))
    assert r.returncode == 4, r.stderr
    assert f"that --tls-ca {other} signed the listener's certificate" in r.stderr


def test_a_missing_certificate_or_ca_is_named_before_anything_starts(tls_plant, tmp_path) -> None:
    creds = str(tls_plant["secrets"].credentials("a0"))
    r = run_cli(*agent_argv(tls_plant, "--credentials", creds))
    assert r.returncode == 2 and "a tls/ endpoint needs --tls-ca" in r.stderr, r.stderr
    r = run_cli(*agent_argv(tls_plant, "--credentials", creds, "--tls-ca", "/nonexistent.pem"))
    assert r.returncode == 2 and "--tls-ca: no such file: /nonexistent.pem" in r.stderr
    r = run_cli("-m", "plant", "--run", "x", "--listen", "tls/127.0.0.1:0", "--record",
                str(tmp_path / "r.mcap"), "--tls-cert", "/nonexistent.pem", "--tls-key",
                "/nonexistent.key")  # fmt: skip
    assert r.returncode == 2 and "plant: --tls-cert: no such file" in r.stderr, r.stderr


def test_a_wrong_role_is_named(tls_plant) -> None:
    creds = str(tls_plant["secrets"].credentials("a0"))
    ca = str(tls_plant["certs"]["good"] / "ca.pem")
    r = run_cli(*agent_argv(tls_plant, "--id", "a1", "--credentials", creds, "--tls-ca", ca))
    assert r.returncode == 2, r.stderr
    assert "--id a1 but --credentials" in r.stderr and "pass --id a0" in r.stderr


def router_says(p: dict, credentials: Path, expected: str, plant_wait: float) -> str:
    """Start a router for the run, read its stderr until ``expected`` (bounded), end it."""
    import select
    import time

    ca = str(p["certs"]["good"] / "ca.pem")
    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.router", "--run", p["run"], "--insecure",
         "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", p["endpoint"],
         "--credentials", str(credentials), "--tls-ca", ca, "--plant-wait", repr(plant_wait)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    seen = ""
    try:
        deadline = time.monotonic() + 60
        while expected not in seen and time.monotonic() < deadline:
            ready, _, _ = select.select([proc.stderr], [], [], 1.0)
            if ready:
                line = proc.stderr.readline()
                if not line:
                    break
                seen += line
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
        proc.stderr.close()
    assert not pid_alive(proc.pid)
    return seen


def free_port() -> int:
    from bus.session import free_loopback_port

    return free_loopback_port()


def test_a_router_with_the_runs_credential_reaches_the_plant(tls_plant) -> None:
    creds = tls_plant["secrets"].credentials("router")
    out = router_says(tls_plant, creds, "reached the run's plant", plant_wait=30.0)
    assert "reached the run's plant" in out and "no plant" not in out, out


def test_a_router_with_a_wrong_password_says_what_to_check(tls_plant, tmp_path: Path) -> None:
    wrong = write_credentials_file(tmp_path / "wrong.cred", Credentials("router", "not-it"))
    out = router_says(tls_plant, wrong, "still trying", plant_wait=1.0)
    assert f"check that --credentials {wrong} is the run's router credential" in out, out
    assert "reached the run's plant" not in out, out
