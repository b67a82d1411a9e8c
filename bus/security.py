"""Who may join a run and what each party may publish, with Zenoh's own mechanisms.

Three of Zenoh's features, none home-made:

- **user/password authentication** (``transport/auth/usrpwd``): the listening session holds a
  dictionary file of ``user:password`` lines; a session that connects must present one of them
  or its link is refused, so it never opens;
- **access control** (``access_control``): on the listening session, rules by user name say
  which keys each party may publish on and subscribe to; everything else is denied and dropped
  by Zenoh before it reaches anyone;
- **TLS** (``tls/HOST:PORT`` endpoints, ``transport/link/tls``): the link is encrypted and the
  connecting side checks the listener's certificate against a root CA.

This module builds the data for them (secrets, the dictionary file, the rules by role) from a
run's keys; ``BusConfig.to_zenoh`` is the one place that writes them into a Zenoh config.

The roles follow the wire protocol (bus/PROTOCOL.md): the plant alone publishes on
``plant/**``; agent ``<id>`` alone on ``agent/<id>/**``, and it reads only the plant's keys and
its own command (agents never read each other, which is the paper's point); the coordinator
alone publishes on ``coord/**``; an observer reads the whole run and publishes nothing.
"""

from __future__ import annotations

import os
import secrets
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bus.keys import RunKeys, validate_agent_id

PUBLISH = ("put", "delete", "liveliness_token")
"""Zenoh message kinds a party sends when it publishes on a key or declares a token there."""

SUBSCRIBE = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
"""Zenoh message kinds a party sends when it subscribes to a key or watches its tokens."""

DELIVER = ("put", "delete", "liveliness_token")
"""Zenoh message kinds the listening session delivers to a subscriber (its egress)."""


@dataclass(frozen=True)
class Credentials:
    """One party's user name and password. ``repr`` never shows the password."""

    user: str
    password: str

    def __post_init__(self) -> None:
        for what, value in (("user", self.user), ("password", self.password)):
            if not isinstance(value, str) or not value:
                raise ValueError(f"credentials: {what} must be a non-empty str")
            if ":" in value or "\n" in value or value != value.strip():
                raise ValueError(
                    f"credentials: {what} must not contain ':', a newline or edge whitespace"
                )

    def __repr__(self) -> str:
        return f"Credentials(user={self.user!r}, password=<hidden>)"

    @classmethod
    def new(cls, user: str) -> Credentials:
        """A fresh random password (``secrets``, 192 bits) for ``user``."""
        return cls(user, secrets.token_urlsafe(24))

    def line(self) -> str:
        """``user:password``: a line of Zenoh's dictionary file, and of a credentials file."""
        return f"{self.user}:{self.password}"

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> Credentials:
        """Read a credentials file (one ``user:password`` line), refusing one others can read."""
        p = Path(path)
        try:
            mode = p.stat().st_mode
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ValueError(f"credentials file {p}: {exc.strerror or exc}") from exc
        if mode & 0o077:
            raise ValueError(
                f"credentials file {p} is readable by others (mode {mode & 0o777:o}); chmod 600 it"
            )
        lines = [ln for ln in text.splitlines() if ln.strip()]
        if len(lines) != 1 or ":" not in lines[0]:
            raise ValueError(f"credentials file {p}: expected one line 'user:password'")
        user, password = lines[0].split(":", 1)
        return cls(user, password)


def write_private(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` to ``path`` readable by its owner only (0600), atomically.

    The file is created 0600 in the same directory and renamed over ``path``, so no reader
    ever sees it half written or with wider permissions.
    """
    p = Path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.")
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def write_users_file(path: str | os.PathLike[str], users: Iterable[Credentials]) -> Path:
    """Zenoh's usrpwd dictionary file (``user:password`` per line), 0600."""
    users = list(users)
    names = [u.user for u in users]
    if len(set(names)) != len(names):
        raise ValueError(f"users file: duplicate user names in {sorted(names)}")
    return write_private(path, "".join(u.line() + "\n" for u in users))


def write_credentials_file(path: str | os.PathLike[str], credentials: Credentials) -> Path:
    """A credentials file for one party (``Credentials.read`` reads it back), 0600."""
    return write_private(path, credentials.line() + "\n")


@dataclass(frozen=True)
class RunRoles:
    """The user name of each party of one run, by role."""

    plant: str
    agents: Mapping[str, str]  # user name -> agent id
    coordinator: str | None = None
    observers: Sequence[str] = ()

    def __post_init__(self) -> None:
        for agent_id in self.agents.values():
            validate_agent_id(agent_id)
        names = [self.plant, *self.agents, *self.observers]
        if self.coordinator is not None:
            names.append(self.coordinator)
        if len(set(names)) != len(names):
            raise ValueError(f"run roles: a user name is given two roles: {sorted(names)}")


def _rule(rule_id: str, messages: Sequence[str], flow: str, key_exprs: Sequence[str]) -> dict:
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": [flow],
        "permission": "allow",
        "key_exprs": list(key_exprs),
    }


def access_control(keys: RunKeys, roles: RunRoles) -> dict[str, Any]:
    """Zenoh ``access_control`` for one run: deny by default, allow each role its keys.

    For each party two kinds of rule: what it may send in (its ``ingress`` on the listening
    session: publications and tokens on its own keys, subscriptions to what it may read), and
    what the listening session may deliver to it (``egress``: the keys it may read).
    """
    plant_keys = [f"{keys.root}/plant/**"]
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []

    def grant(user: str, publish: Sequence[str], read: Sequence[str]) -> None:
        n = len(subjects)
        subject = f"s{n}"
        subjects.append({"id": subject, "usernames": [user]})
        ids = []
        if publish:
            rules.append(_rule(f"r{n}-publish", PUBLISH, "ingress", publish))
            ids.append(f"r{n}-publish")
        if read:
            rules.append(_rule(f"r{n}-subscribe", SUBSCRIBE, "ingress", read))
            rules.append(_rule(f"r{n}-deliver", DELIVER, "egress", read))
            ids += [f"r{n}-subscribe", f"r{n}-deliver"]
        policies.append({"rules": ids, "subjects": [subject]})

    grant(roles.plant, plant_keys, [keys.all])
    for user, agent_id in roles.agents.items():
        grant(user, [f"{keys.root}/agent/{agent_id}/**"], [*plant_keys, keys.command(agent_id)])
    if roles.coordinator is not None:
        grant(
            roles.coordinator,
            [f"{keys.root}/coord/**"],
            [*plant_keys, keys.all_attachments, keys.all_alive],
        )
    for user in roles.observers:
        grant(user, [], [keys.all])
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
