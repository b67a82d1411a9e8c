"""Zenoh's own authentication, access control and TLS, as bus/security.py configures them.

A listening "plant" session holds the run's users file and its rules by role; clients connect
as agents, an intruder, or with the wrong secrets. A forbidden publication is proved dropped
without sleeping: the same sender then publishes an allowed marker on the same link, and the
session that routes both handles them in order, so once the marker has arrived the forbidden
message would have arrived before it.
"""

from __future__ import annotations

import os
import stat
import subprocess
import threading
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest

from bus.keys import RunKeys
from bus.messages import AgentForce, PlantState
from bus.security import (
    Credentials,
    RunRoles,
    access_control,
    write_credentials_file,
    write_users_file,
)
from bus.session import Bus, BusConfig, BusError, free_loopback_port

ROOT = Path(__file__).resolve().parents[2]
WAIT = 10.0


def force(agent_id: str, fx: float) -> AgentForce:
    return AgentForce(agent_id, 0, (fx, 0.0), 0.0)


def state(seq: int) -> PlantState:
    zero = (0.0, 0.0, 0.0)
    return PlantState(seq, 0.01 * seq, zero, zero, zero, zero)


class Seen:
    """Messages one subscription received, with a wait for one that matches."""

    def __init__(self) -> None:
        self.items: list[tuple[str, object]] = []
        self._cond = threading.Condition()

    def __call__(self, key: str, msg: object) -> None:
        with self._cond:
            self.items.append((key, msg))
            self._cond.notify_all()

    def wait_for(self, pred, timeout: float = WAIT) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: any(pred(k, m) for k, m in self.items), timeout)


@pytest.fixture
def secured(tmp_path: Path) -> Iterator[dict]:
    """A router-mode plant session with a users file and the run's rules; agents a0 and a1."""
    keys = RunKeys(f"sec-{os.getpid()}-{tmp_path.name[-6:]}")
    users = {name: Credentials.new(name) for name in ("plant", "a0", "a1", "viewer")}
    users_file = write_users_file(tmp_path / "users", users.values())
    files = {
        name: str(write_credentials_file(tmp_path / f"{name}.cred", c)) for name, c in users.items()
    }
    roles = RunRoles(plant="plant", agents={"a0": "a0", "a1": "a1"}, observers=("viewer",))
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    plant = Bus(
        BusConfig(
            mode="router",
            listen=(endpoint,),
            users_file=str(users_file),
            credentials_file=files["plant"],
            access_control=access_control(keys, roles),
        )
    )
    with plant:
        yield {"keys": keys, "plant": plant, "endpoint": endpoint, "files": files, "tmp": tmp_path}


def client(endpoint: str, credentials_file: str | None, **kw) -> Bus:
    return Bus(
        BusConfig(mode="client", connect=(endpoint,), credentials_file=credentials_file, **kw)
    )


def test_without_credentials_or_with_a_wrong_password_a_session_cannot_connect(secured) -> None:
    with pytest.raises(BusError):
        client(secured["endpoint"], None).close()
    wrong = write_credentials_file(secured["tmp"] / "wrong.cred", Credentials("a0", "not-it"))
    with pytest.raises(BusError, match="credentials or CA are not the run's"):
        client(secured["endpoint"], str(wrong)).close()
    # The right password of a known user does connect (so the refusals above were the secrets).
    client(secured["endpoint"], secured["files"]["a0"]).close()


def test_each_agent_publishes_only_on_its_own_keys(secured) -> None:
    keys, plant = secured["keys"], secured["plant"]
    forces, states_at_a1 = Seen(), Seen()
    plant.subscribe(f"{keys.root}/agent/*/force", AgentForce, forces)
    with ExitStack() as stack:
        a0 = stack.enter_context(client(secured["endpoint"], secured["files"]["a0"]))
        a1 = stack.enter_context(client(secured["endpoint"], secured["files"]["a1"]))
        a1.subscribe(keys.state, PlantState, states_at_a1)
        plant_state = plant.publisher(keys.state)
        assert plant_state.wait_for_subscribers(WAIT)
        a0.put(keys.force("a1"), force("a1", 1e9))  # a1's key: not a0's to publish on
        a0.put(keys.state, state(999))  # a fake plant state
        a0.put(keys.force("a0"), force("a0", 1.0))  # allowed: the marker
        assert forces.wait_for(lambda k, m: m.agent_id == "a0"), "a0's own force never arrived"
        plant_state.put(state(1))
        assert states_at_a1.wait_for(lambda k, m: m.seq == 1), "the plant's state never reached a1"
    assert [m.agent_id for _, m in forces.items] == ["a0"], forces.items
    assert [m.seq for _, m in states_at_a1.items] == [1], states_at_a1.items


def test_an_agent_cannot_read_another_agents_force_but_an_observer_can(secured) -> None:
    keys, plant = secured["keys"], secured["plant"]
    at_plant, at_viewer, at_a0, states_at_a0 = Seen(), Seen(), Seen(), Seen()
    plant.subscribe(keys.force("a1"), AgentForce, at_plant)
    with ExitStack() as stack:
        a0 = stack.enter_context(client(secured["endpoint"], secured["files"]["a0"]))
        viewer = stack.enter_context(client(secured["endpoint"], secured["files"]["viewer"]))
        a1 = stack.enter_context(client(secured["endpoint"], secured["files"]["a1"]))
        a0.subscribe(keys.force("a1"), AgentForce, at_a0)  # not a0's to read
        a0.subscribe(keys.state, PlantState, states_at_a0)  # declared after it, same link
        viewer.subscribe(keys.force("a1"), AgentForce, at_viewer)
        plant_state = plant.publisher(keys.state)
        seq = 0
        while not (states_at_a0.items and at_viewer.items) and seq < 100:
            seq += 1  # until both of the later subscriptions are in place
            plant_state.put(state(seq))
            a1.put(keys.force("a1"), AgentForce("a1", seq, (1.0, 0.0), 0.0))
            at_viewer.wait_for(lambda k, m: True, timeout=0.1)
        assert states_at_a0.items and at_viewer.items, "subscriptions never took effect"
        # The plant routes a1's force before it puts the state that follows it, on a0's link
        # in that order: once a0 has that state, a forwarded force would have come first.
        a1.put(keys.force("a1"), AgentForce("a1", 1000, (1.0, 0.0), 0.0))
        assert at_plant.wait_for(lambda k, m: m.seq == 1000)
        plant_state.put(state(1000))
        assert states_at_a0.wait_for(lambda k, m: m.seq == 1000)
        assert at_viewer.wait_for(lambda k, m: m.seq == 1000), "an observer reads the whole run"
    assert at_a0.items == [], "agents never read each other"


@pytest.fixture
def certs(tmp_path: Path) -> dict[str, Path]:
    """Throwaway certificates made now by the repository's script (none is ever committed)."""
    out = {}
    for name in ("good", "other"):
        d = tmp_path / name
        subprocess.run(
            ["bash", str(ROOT / "deploy" / "make_certs.sh"), str(d)],
            check=True,
            timeout=60,
            capture_output=True,
        )
        out[name] = d
    return out


def test_tls_with_credentials_connects_only_with_the_runs_ca(tmp_path: Path, certs) -> None:
    keys = RunKeys(f"tls-{os.getpid()}")
    a0 = Credentials.new("a0")
    users = write_users_file(tmp_path / "users", [a0, Credentials.new("plant")])
    a0_file = str(write_credentials_file(tmp_path / "a0.cred", a0))
    good = certs["good"]
    endpoint = f"tls/127.0.0.1:{free_loopback_port()}"
    listener = BusConfig(
        mode="router",
        listen=(endpoint,),
        users_file=str(users),
        tls_certificate=str(good / "server.pem"),
        tls_private_key=str(good / "server.key"),
        access_control=access_control(keys, RunRoles(plant="plant", agents={"a0": "a0"})),
    )
    forces = Seen()
    with Bus(listener) as plant:
        plant.subscribe(keys.force("a0"), AgentForce, forces)
        with client(endpoint, a0_file, tls_root_ca=str(good / "ca.pem")) as agent:
            agent.put(keys.force("a0"), force("a0", 2.0))
            assert forces.wait_for(lambda k, m: m.f == (2.0, 0.0))
        with pytest.raises(BusError):  # a CA that did not sign the plant's certificate
            client(endpoint, a0_file, tls_root_ca=str(certs["other"] / "ca.pem")).close()
        with pytest.raises(ValueError, match="tls_root_ca"):  # no CA at all: refused up front
            client(endpoint, a0_file)


def test_a_tls_listener_without_its_certificate_is_refused_up_front() -> None:
    with pytest.raises(ValueError, match="tls_certificate and tls_private_key"):
        BusConfig(mode="router", listen=("tls/127.0.0.1:7447",))


def test_secrets_files_are_private_and_never_shown(tmp_path: Path) -> None:
    c = Credentials.new("a0")
    path = write_credentials_file(tmp_path / "a0.cred", c)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert Credentials.read(path) == c
    assert c.password not in repr(c)
    assert c.password not in repr(BusConfig(credentials_file=str(path)))
    path.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        Credentials.read(path)
    users = write_users_file(tmp_path / "users", [c, Credentials.new("a1")])
    assert stat.S_IMODE(users.stat().st_mode) == 0o600
    assert users.read_text().splitlines()[0] == f"a0:{c.password}"
    with pytest.raises(ValueError, match="duplicate"):
        write_users_file(tmp_path / "dup", [c, Credentials.new("a0")])


def test_a_user_name_with_two_roles_is_refused() -> None:
    with pytest.raises(ValueError, match="two roles"):
        RunRoles(plant="p", agents={"p": "a0"})
