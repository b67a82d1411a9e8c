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

import ipaddress
import json
import os
import secrets
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus.keys import RunKeys, validate_agent_id

PUBLISH = ("put", "delete", "liveliness_token")
"""Zenoh message kinds a party sends when it publishes on a key or declares a token there."""

SUBSCRIBE = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
"""Zenoh message kinds a party sends when it subscribes to a key or watches its tokens."""

DELIVER = ("put", "delete", "liveliness_token")
"""Zenoh message kinds the listening session delivers to a subscriber (its egress)."""

INTEREST = ("declare_subscriber",)
"""What a publisher must be told: who subscribes (a client filters its puts at the source)."""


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
    routers: Sequence[str] = ()  # forward for agents on other hosts (their own ACL checks them)
    groups: Mapping[str, Sequence[str]] = field(default_factory=dict)  # user -> its agents' ids

    def __post_init__(self) -> None:
        for agent_id in [*self.agents.values(), *(a for g in self.groups.values() for a in g)]:
            validate_agent_id(agent_id)
        names = [self.plant, *self.agents, *self.observers, *self.routers, *self.groups]
        if self.coordinator is not None:
            names.append(self.coordinator)
        if len(set(names)) != len(names):
            raise ValueError(f"run roles: a user name is given two roles: {sorted(names)}")


def _agent_users(roles: RunRoles) -> dict[str, tuple[str, ...]]:
    """Each agent user and the agent ids it may act as (one, or a process's group)."""
    out = {user: (agent_id,) for user, agent_id in roles.agents.items()}
    out.update({user: tuple(ids) for user, ids in roles.groups.items()})
    return out


def _rule(
    rule_id: str,
    messages: Sequence[str],
    flow: str,
    key_exprs: Sequence[str],
    permission: str = "allow",
) -> dict:
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": [flow],
        "permission": permission,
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
            # The subscriptions must reach it: a Zenoh client sends a put only once it knows
            # that someone subscribes to it (it filters at the source). The plant's are on
            # wildcards (agent/*/force), which a rule on agent/<id>/** does not include.
            rules.append(_rule(f"r{n}-interest", INTEREST, "egress", [keys.all]))
            ids += [f"r{n}-publish", f"r{n}-interest"]
        if read:
            rules.append(_rule(f"r{n}-subscribe", SUBSCRIBE, "ingress", read))
            rules.append(_rule(f"r{n}-deliver", DELIVER, "egress", read))
            ids += [f"r{n}-subscribe", f"r{n}-deliver"]
        policies.append({"rules": ids, "subjects": [subject]})

    grant(roles.plant, plant_keys, [keys.all])
    for user, ids in _agent_users(roles).items():
        grant(
            user,
            [f"{keys.root}/agent/{a}/**" for a in ids],
            [*plant_keys, *(keys.command(a) for a in ids)],
        )
    if roles.coordinator is not None:
        grant(
            roles.coordinator,
            [f"{keys.root}/coord/**"],
            [*plant_keys, keys.all_attachments, keys.all_alive],
        )
    for user in roles.observers:
        grant(user, [], [keys.all])
    for user in roles.routers:
        # A router's link carries the messages of every party behind it; the router's own
        # rules (router_access_control) hold each of them to its keys.
        grant(user, [f"{keys.root}/agent/**", f"{keys.root}/coord/**"], [keys.all])
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_access_control(keys: RunKeys, roles: RunRoles) -> dict[str, Any]:
    """Zenoh ``access_control`` for a router that agents on another host connect to.

    The router connects to the plant, so the plant's link into it carries no user name the
    router has checked (TLS and the CA prove it is the plant); it is allowed by default. Each
    party that logs in to the router is denied what is not its own: an agent every other
    agent's keys, ``plant/**`` and ``coord/**``; the coordinator ``plant/**`` and
    ``agent/**``; an observer any publication. Deny rules win over the default, so the plant
    still sees, on the router's link, only what each party may send (and its own rules for
    the router's user hold the router itself to ``agent/**`` and ``coord/**``).
    """
    root = keys.root
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []

    def deny(user: str, publish: Sequence[str], read: Sequence[str]) -> None:
        n = len(subjects)
        subjects.append({"id": f"s{n}", "usernames": [user]})
        ids = []
        if publish:
            rules.append(_rule(f"r{n}-publish", PUBLISH, "ingress", publish, "deny"))
            ids.append(f"r{n}-publish")
        if read:
            rules.append(_rule(f"r{n}-subscribe", SUBSCRIBE, "ingress", read, "deny"))
            rules.append(_rule(f"r{n}-deliver", DELIVER, "egress", read, "deny"))
            ids += [f"r{n}-subscribe", f"r{n}-deliver"]
        policies.append({"rules": ids, "subjects": [f"s{n}"]})

    users = _agent_users(roles)
    agent_ids = sorted({a for ids in users.values() for a in ids})
    for user, ids in users.items():
        others = [f"{root}/agent/{a}/**" for a in agent_ids if a not in ids]
        others_commands = [keys.command(a) for a in agent_ids if a not in ids]
        deny(user, [f"{root}/plant/**", f"{root}/coord/**", *others], [*others, *others_commands])
    if roles.coordinator is not None:
        deny(roles.coordinator, [f"{root}/plant/**", f"{root}/agent/**"], [])
    for user in roles.observers:
        deny(user, ["**"], [])
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


PLANT_USER = "plant"
COORDINATOR_USER = "coordinator"
OBSERVER_USER = "monitor"
ROUTER_USER = "router"
SPARE_PREFIX = "hand"  # spare agent ids: hand0, hand1, ...


@dataclass(frozen=True)
class RunSecrets:
    """A run's secrets directory (0700): the users file, the roles, one credentials file each.

    Layout: ``users`` (Zenoh's dictionary), ``roles.json`` (user name -> role), ``<user>.cred``
    for the plant, the coordinator, the observer, the router and each agent the run starts, and
    ``spare/<id>.cred`` for agents joined by hand; a hand-joined agent claims one by renaming
    it into ``claimed/`` (``claim_spare``), so two never get the same. Agent user names are
    their agent ids. Every file is 0600.
    """

    directory: Path

    @property
    def users_file(self) -> Path:
        return self.directory / "users"

    @property
    def roles_file(self) -> Path:
        return self.directory / "roles.json"

    def credentials(self, user: str) -> Path:
        return self.directory / f"{user}.cred"

    @classmethod
    def create(
        cls,
        directory: str | os.PathLike[str],
        agents: Sequence[str | Sequence[str]],
        spare: int = 0,
    ) -> RunSecrets:
        """Fresh random secrets for every party of a run, written under ``directory``.

        ``agents``: an agent id per agent process, or a list of ids for a process that runs a
        group of agents (its user, ``first..last``, acts for each of them); ``spare``: how many
        spare agent credentials to leave for agents joined by hand.
        """
        d = Path(directory)
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
        d.chmod(0o700)  # also when it existed, and whatever the umask
        spare_ids = [f"{SPARE_PREFIX}{k}" for k in range(spare)]
        singles = [a for a in agents if isinstance(a, str)]
        groups = {group_user(g): tuple(g) for g in agents if not isinstance(g, str)}
        roles = RunRoles(
            plant=PLANT_USER,
            agents={a: a for a in [*singles, *spare_ids]},
            coordinator=COORDINATOR_USER,
            observers=(OBSERVER_USER,),
            routers=(ROUTER_USER,),
            groups=groups,
        )
        users = {u: Credentials.new(u) for u in _user_names(roles)}
        write_users_file(d / "users", users.values())
        write_private(d / "roles.json", json.dumps(_roles_dict(roles), indent=1))
        for sub in ("spare", "claimed"):
            (d / sub).mkdir(mode=0o700, exist_ok=True)
        for user, c in users.items():
            where = d / "spare" if user in spare_ids else d
            write_credentials_file(where / f"{user}.cred", c)
        return cls(d)

    def roles(self) -> RunRoles:
        try:
            data = json.loads(self.roles_file.read_text(encoding="utf-8"))
            return RunRoles(
                plant=data["plant"],
                agents=dict(data["agents"]),
                coordinator=data.get("coordinator"),
                observers=tuple(data.get("observers", ())),
                routers=tuple(data.get("routers", ())),
                groups={u: tuple(ids) for u, ids in data.get("groups", {}).items()},
            )
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"roles file {self.roles_file}: {exc}") from exc

    def claim_spare(self, agent_id: str | None = None) -> Path:
        """Take an unused spare agent credential (that of ``agent_id`` if given); its path.

        The claim is a rename into ``claimed/``: atomic, so of two agents that try the same
        file one gets it and the other moves on to the next.
        """
        spare = self.directory / "spare"
        names = [f"{agent_id}.cred"] if agent_id else sorted(p.name for p in spare.glob("*.cred"))
        for name in names:
            target = self.directory / "claimed" / name
            try:
                os.rename(spare / name, target)
            except FileNotFoundError:
                continue
            return target
        left = sorted(p.stem for p in spare.glob("*.cred"))
        which = f" for agent {agent_id!r}" if agent_id else ""
        raise ValueError(
            f"no spare agent credentials left{which} in {spare} (left: {left or 'none'}); "
            "start the run with more --join-slots, or pass --credentials FILE"
        )


def group_user(agent_ids: Sequence[str]) -> str:
    """The user name of a process that runs a group of agents: ``first..last``."""
    return f"{agent_ids[0]}..{agent_ids[-1]}"


def _user_names(roles: RunRoles) -> list[str]:
    names = [roles.plant, *roles.agents, *roles.groups, *roles.observers, *roles.routers]
    return names + ([roles.coordinator] if roles.coordinator is not None else [])


def _roles_dict(roles: RunRoles) -> dict[str, Any]:
    return {
        "plant": roles.plant,
        "agents": dict(roles.agents),
        "coordinator": roles.coordinator,
        "observers": list(roles.observers),
        "routers": list(roles.routers),
        "groups": {u: list(ids) for u, ids in roles.groups.items()},
    }


def endpoint_host(endpoint: str) -> str:
    """The host part of a Zenoh endpoint: ``tcp/10.0.0.1:7447`` -> ``10.0.0.1``."""
    address = endpoint.split("/", 1)[1].split("#", 1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    return host.strip("[]")


def is_loopback(endpoint: str) -> bool:
    """True if the endpoint's host is loopback (127.0.0.0/8, ::1, localhost)."""
    host = endpoint_host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name other than localhost: may be any interface


def check_exposure(
    listen: Sequence[str], *, tls: bool, credentials: bool, insecure: bool, who: str
) -> None:
    """Refuse to listen off loopback without TLS and credentials, unless ``insecure``.

    ``tls``: the listener has a certificate and key; ``credentials``: a users file (and its
    access-control rules). Raises ValueError saying what an open listener would allow.
    """
    if insecure:
        return
    for ep in listen:
        if is_loopback(ep):
            continue
        missing = []
        if not (ep.startswith("tls/") and tls):
            missing.append("TLS (a tls/ endpoint with --tls-cert and --tls-key)")
        if not credentials:
            missing.append("credentials (--secrets DIR)")
        if missing:
            port = ep.rsplit(":", 1)[-1]
            raise ValueError(
                f"{who}: refusing to listen on {ep} without {' and '.join(missing)}: anyone who "
                f"can reach port {port} could push the object and read the run. Give them, or "
                "say --insecure to allow exactly that"
            )
