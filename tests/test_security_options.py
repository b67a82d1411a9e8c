"""The refusal to listen off loopback without TLS and credentials, and the option checks."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from bus.security import RunSecrets, check_exposure, is_loopback
from deploy import router
from deploy.run_spec import RunSpec
from plant import process


@pytest.mark.parametrize(
    ("endpoint", "loopback"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/127.3.0.9:7447", True),
        ("tls/localhost:7447", True),
        ("tcp/[::1]:7447", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:7447", False),
        ("tls/10.0.0.1:7447", False),
        ("tcp/plant.example:7447", False),
    ],
)
def test_loopback_endpoints_are_told_apart(endpoint: str, loopback: bool) -> None:
    assert is_loopback(endpoint) is loopback


def test_listening_off_loopback_needs_tls_and_credentials_or_insecure() -> None:
    ep = "tcp/0.0.0.0:7447"
    with pytest.raises(ValueError, match="anyone who can reach port 7447 could push the object"):
        check_exposure([ep], tls=False, credentials=True, insecure=False, who="plant")
    with pytest.raises(ValueError, match=r"without credentials \(--secrets DIR\)"):
        check_exposure(["tls/0.0.0.0:7447"], tls=True, credentials=False, insecure=False, who="p")
    with pytest.raises(ValueError, match="TLS"):  # a certificate does not make tcp/ TLS
        check_exposure([ep], tls=True, credentials=True, insecure=False, who="plant")
    check_exposure(["tls/0.0.0.0:7447"], tls=True, credentials=True, insecure=False, who="p")
    check_exposure([ep], tls=False, credentials=False, insecure=True, who="plant")
    check_exposure(["tcp/127.0.0.1:7447"], tls=False, credentials=False, insecure=False, who="p")


def _plant_args(*extra: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    process.add_arguments(p)
    return p.parse_args(["--run", "r", "--record", "x.mcap", *extra])


def test_the_plant_refuses_an_open_listener_unless_insecure() -> None:
    with pytest.raises(ValueError, match="plant: refusing to listen on tcp/0.0.0.0:7447"):
        process.config_from_args(_plant_args("--listen", "tcp/0.0.0.0:7447"))
    config = process.config_from_args(_plant_args("--listen", "tcp/0.0.0.0:7447", "--insecure"))
    assert config.bus.listen == ("tcp/0.0.0.0:7447",)
    with pytest.raises(ValueError, match="--tls-cert: no such file"):
        process.config_from_args(
            _plant_args("--listen", "tls/0.0.0.0:7447", "--tls-cert", "/nonexistent/c.pem",
                        "--tls-key", "/nonexistent/k.pem")
        )  # fmt: skip


def test_the_plant_takes_the_runs_secrets_and_rules(tmp_path: Path) -> None:
    secrets = RunSecrets.create(tmp_path / "s", ["a0"], spare=1)
    config = process.config_from_args(
        _plant_args("--listen", "tcp/127.0.0.1:7447", "--secrets", str(secrets.directory))
    )
    assert config.bus.users_file == str(secrets.users_file)
    users = [s["usernames"][0] for s in config.bus.access_control["subjects"]]
    assert {"plant", "a0", "hand0", "coordinator", "monitor", "router"} <= set(users)
    assert config.bus.access_control["default_permission"] == "deny"


def test_a_router_refuses_an_open_listener_unless_insecure() -> None:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    router.register(sub)
    args = p.parse_args(["router", "--listen", "tcp/0.0.0.0:7448", "--runs-dir", "/nonexistent"])
    with pytest.raises(ValueError, match="router: refusing to listen on tcp/0.0.0.0:7448"):
        router.config_from_args(args)
    args = p.parse_args(["router", "--listen", "tcp/0.0.0.0:7448", "--insecure"])
    assert router.config_from_args(args).listen == ("tcp/0.0.0.0:7448",)


def test_eciton_run_refuses_an_open_listener_unless_insecure(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="eciton run: refusing to listen on tcp/10.1.2.3:7447"):
        RunSpec(run="r", agents=(), out_dir=tmp_path, listen=("tcp/10.1.2.3:7447",))
    RunSpec(run="r", agents=(), out_dir=tmp_path, listen=("tcp/10.1.2.3:7447",), secure=False)


def test_spare_credentials_are_claimed_once(tmp_path: Path) -> None:
    secrets = RunSecrets.create(tmp_path / "s", ["a0"], spare=2)
    first, second = secrets.claim_spare(), secrets.claim_spare()
    assert {first.stem, second.stem} == {"hand0", "hand1"}
    with pytest.raises(ValueError, match="no spare agent credentials left"):
        secrets.claim_spare()
    with pytest.raises(ValueError, match="for agent 'hand0'"):
        secrets.claim_spare("hand0")
