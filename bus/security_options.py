"""The security options every Eciton process shares on its command line, and their checks.

A listening process (the plant, a router) takes ``--secrets DIR`` (a run's secrets directory,
bus.security.RunSecrets: its users file and roles), ``--tls-cert`` / ``--tls-key`` (what a
``tls/`` listener presents) and ``--insecure``; a connecting process (an agent, the
coordinator, a router towards the plant) takes ``--credentials FILE`` (its own
``user:password``, a 0600 file) and ``--tls-ca`` (the CA the listener's certificate must chain
to). Secrets are only ever read from files: nothing secret is in argv.

Every check here names the option to fix, so a mistake is a one-line error before any session
is opened.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bus.keys import RunKeys
from bus.security import (
    Credentials,
    RunSecrets,
    access_control,
    check_exposure,
    router_access_control,
)

SECRETS_SUBDIR = "secrets"  # a run's secrets directory inside its run directory


def run_secrets_dir(runs_dir: str | Path, run: str) -> Path:
    """Where `eciton run` writes run ``run``'s secrets: RUNS_DIR/RUN/secrets."""
    return Path(runs_dir) / run / SECRETS_SUBDIR


def add_listener_arguments(p: argparse.ArgumentParser) -> None:
    """--secrets, --tls-cert, --tls-key, --insecure: a process that others connect to."""
    p.add_argument(
        "--secrets",
        default=None,
        metavar="DIR",
        help="the run's secrets directory (users file and roles; `eciton run` writes one in "
        "RUNS_DIR/RUN/secrets): only its users may connect, each only to its own keys",
    )
    p.add_argument(
        "--tls-cert", default=None, metavar="PEM", help="certificate a tls/ listener presents"
    )
    p.add_argument("--tls-key", default=None, metavar="PEM", help="its private key")
    p.add_argument(
        "--insecure",
        action="store_true",
        help="allow listening off loopback without TLS and credentials: anyone who can reach "
        "the port can then push the object and read the run",
    )


def add_client_arguments(p: argparse.ArgumentParser, *, tls_ca: bool = True) -> None:
    """--credentials and --tls-ca: a process that connects to a secured listener."""
    p.add_argument(
        "--credentials",
        default=None,
        metavar="FILE",
        help="this process's user:password file (0600) for a secured run",
    )
    if tls_ca:
        p.add_argument(
            "--tls-ca",
            default=None,
            metavar="PEM",
            help="CA that the listener's certificate must chain to (tls/ endpoints)",
        )


def _file(path: str | None, flag: str, who: str) -> str | None:
    if path is not None and not Path(path).is_file():
        raise ValueError(f"{who}: {flag}: no such file: {path}")
    return path


def listener_fields(
    args: argparse.Namespace, run: str | None, listen: tuple[str, ...], who: str, role: str
) -> dict[str, Any]:
    """BusConfig fields of a listener from its options (``role``: "plant" or "router").

    The plant holds the run's rules by role (bus.security.access_control); a router those that
    hold each party behind it to its own keys (bus.security.router_access_control).
    """
    cert = _file(args.tls_cert, "--tls-cert", who)
    key = _file(args.tls_key, "--tls-key", who)
    if (cert is None) != (key is None):
        raise ValueError(f"{who}: --tls-cert and --tls-key go together")
    if any(ep.startswith("tls/") for ep in listen) and cert is None:
        raise ValueError(f"{who}: a tls/ listen endpoint needs --tls-cert and --tls-key")
    fields: dict[str, Any] = {"tls_certificate": cert, "tls_private_key": key}
    if args.secrets is not None:
        secrets = RunSecrets(Path(args.secrets))
        if not secrets.users_file.is_file():
            raise ValueError(f"{who}: --secrets {args.secrets}: no users file in it")
        if run is None:
            raise ValueError(f"{who}: --secrets needs --run (the rules are per run)")
        roles = secrets.roles()
        build = access_control if role == "plant" else router_access_control
        fields["users_file"] = str(secrets.users_file)
        fields["access_control"] = build(RunKeys(run), roles)
    check_exposure(
        listen,
        tls=cert is not None,
        credentials=args.secrets is not None,
        insecure=args.insecure,
        who=who,
    )
    return fields


def client_fields(
    args: argparse.Namespace, who: str, credentials: str | Path | None = None
) -> dict[str, Any]:
    """BusConfig fields of a connecting process (``credentials`` overrides --credentials)."""
    own = credentials if credentials is not None else args.credentials
    own = _file(None if own is None else str(own), "--credentials", who)
    if own is not None:
        try:
            Credentials.read(own)
        except ValueError as exc:
            raise ValueError(f"{who}: --credentials: {exc}") from None
    ca = _file(getattr(args, "tls_ca", None), "--tls-ca", who)
    connect = getattr(args, "connect", None) or ()
    if any(ep.startswith("tls/") for ep in connect) and ca is None:
        raise ValueError(
            f"{who}: a tls/ endpoint needs --tls-ca (the CA that signed the listener's certificate)"
        )
    return {"credentials_file": own, "tls_root_ca": ca}


def open_error(who: str, fields: dict[str, Any], endpoints: tuple[str, ...], exc: Exception) -> str:
    """The message for a session that could not open: what to check, by option name."""
    checks = []
    if fields.get("credentials_file"):
        checks.append(f"that --credentials {fields['credentials_file']} is one of the run's")
    else:
        checks.append("whether the run is secured (then pass --credentials FILE)")
    if fields.get("tls_root_ca"):
        checks.append(f"that --tls-ca {fields['tls_root_ca']} signed the listener's certificate")
    return (
        f"{who}: cannot join through {', '.join(endpoints)}: check that it is up, "
        + ", ".join(checks)
        + f" (Zenoh: {exc.__cause__ or exc})"
    )
