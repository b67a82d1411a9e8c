"""Zenoh key expressions of one Eciton run.

Every key of a run lives under ``eciton/<run>/``; a second run on the same Zenoh network
(another ``run`` name) can never see the first one's messages. This module only builds and
parses strings: it does not import zenoh.

Layout (see ``bus/PROTOCOL.md``)::

    eciton/<run>/plant/state               PlantState      plant -> agents
    eciton/<run>/plant/progress            PlantState      plant -> monitors (sub-sampled)
    eciton/<run>/plant/view                PlantView       plant -> viewers (a few per s)
    eciton/<run>/plant/events              PlantEvent      plant -> anyone
    eciton/<run>/plant/alive               liveliness token of the plant
    eciton/<run>/agent/<id>/hardware       AgentHardware   agent -> plant (declared on joining)
    eciton/<run>/agent/<id>/force          AgentForce      agent -> plant
    eciton/<run>/agent/<id>/alive          liveliness token of the agent
    eciton/<run>/agent/<id>/telemetry      AgentTelemetry  agent -> anyone
    eciton/<run>/agent/<id>/attachment     AgentAttachment agent -> coordinator (centralized)
    eciton/<run>/coord/<id>/command        ForceCommand    coordinator -> agent (centralized)
"""

from __future__ import annotations

import re
from dataclasses import dataclass

PREFIX = "eciton"
"""First chunk of every Eciton key expression."""

AGENT_SUFFIXES: tuple[str, ...] = ("hardware", "force", "alive", "telemetry", "attachment")
"""Last chunk of the keys under ``eciton/<run>/agent/<id>/``."""

COORD_SUFFIXES: tuple[str, ...] = ("command",)
"""Last chunk of the keys under ``eciton/<run>/coord/<id>/``."""

_NAME_RE = re.compile(r"[A-Za-z0-9_-]+")


def _validate_name(value: object, what: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a str, got {type(value).__name__}")
    if not value:
        raise ValueError(f"{what} must not be empty")
    if _NAME_RE.fullmatch(value) is None:
        bad = sorted({c for c in value if _NAME_RE.fullmatch(c) is None})
        raise ValueError(f"{what} {value!r} has characters outside [A-Za-z0-9_-]: {''.join(bad)!r}")
    return value


def validate_agent_id(agent_id: str) -> str:
    """Return ``agent_id`` unchanged if it is a valid agent id, else raise ValueError.

    A valid id is non-empty and uses only ``[A-Za-z0-9_-]``, so it is exactly one key chunk
    with no wildcard (``*``, ``$``), separator (``/``) or other Zenoh-special character.
    """
    return _validate_name(agent_id, "agent id")


def is_valid_agent_id(agent_id: object) -> bool:
    """True if ``agent_id`` is a str that ``validate_agent_id`` accepts (no exception)."""
    return isinstance(agent_id, str) and _NAME_RE.fullmatch(agent_id) is not None


def agent_id_in_key(key: str) -> str | None:
    """The ``<id>`` chunk of any run's per-agent key, or None for other keys.

    Matches ``eciton/<run>/agent/<id>/<suffix>`` and ``eciton/<run>/coord/<id>/<suffix>`` for
    the known suffixes, whatever the run. The Bus uses it to check that a message's
    ``agent_id`` field matches the key it arrived on.
    """
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != PREFIX:
        return None
    section, agent_id, suffix = parts[2], parts[3], parts[4]
    if section == "agent" and suffix in AGENT_SUFFIXES:
        return agent_id if is_valid_agent_id(agent_id) else None
    if section == "coord" and suffix in COORD_SUFFIXES:
        return agent_id if is_valid_agent_id(agent_id) else None
    return None


@dataclass(frozen=True)
class RunKeys:
    """All key expressions of one run, named ``run`` (``[A-Za-z0-9_-]+``)."""

    run: str

    def __post_init__(self) -> None:
        _validate_name(self.run, "run name")

    @property
    def root(self) -> str:
        """``eciton/<run>``: the prefix of every key of this run."""
        return f"{PREFIX}/{self.run}"

    @property
    def all(self) -> str:
        """``eciton/<run>/**``: every key of this run (e.g. for a recorder)."""
        return f"{self.root}/**"

    @property
    def state(self) -> str:
        """Key of PlantState, published by the plant every tick."""
        return f"{self.root}/plant/state"

    @property
    def progress(self) -> str:
        """Key of PlantState sub-sampled to a few per wall second, for monitors and launchers.

        A monitor that only shows progress has no use for every tick, and each message it
        receives costs it a wake-up (a third of a core at 800 lockstep ticks per second).
        """
        return f"{self.root}/plant/progress"

    @property
    def view(self) -> str:
        """Key of PlantView: a tick's pose, error and applied forces, for a live view.

        Published at a bounded wall rate off the plant's tick (plant.outlets.ViewPublisher), so
        a viewer follows the forces without subscribing to any agent's force key (each such
        subscription makes the plant, as the agents' router, deliver every force twice).
        """
        return f"{self.root}/plant/view"

    @property
    def events(self) -> str:
        """Key of PlantEvent, published by the plant on start/join/leave/stale/end/..."""
        return f"{self.root}/plant/events"

    @property
    def plant_alive(self) -> str:
        """Key of the plant's liveliness token (not matched by ``all_alive``)."""
        return f"{self.root}/plant/alive"

    @property
    def coordinator_alive(self) -> str:
        """Key of the centralized coordinator's liveliness token (centralized mode only)."""
        return f"{self.root}/coord/alive"

    def _agent(self, agent_id: str, suffix: str) -> str:
        return f"{self.root}/agent/{validate_agent_id(agent_id)}/{suffix}"

    def force(self, agent_id: str) -> str:
        """Key of the AgentForce published by agent ``agent_id``."""
        return self._agent(agent_id, "force")

    def hardware(self, agent_id: str) -> str:
        """Key of the AgentHardware (mounting point, rated force) declared by ``agent_id``."""
        return self._agent(agent_id, "hardware")

    def alive(self, agent_id: str) -> str:
        """Key of agent ``agent_id``'s liveliness token."""
        return self._agent(agent_id, "alive")

    def telemetry(self, agent_id: str) -> str:
        """Key of the AgentTelemetry published by agent ``agent_id``."""
        return self._agent(agent_id, "telemetry")

    def attachment(self, agent_id: str) -> str:
        """Key of the AgentAttachment (measured r_hat) of agent ``agent_id`` (centralized mode)."""
        return self._agent(agent_id, "attachment")

    def command(self, agent_id: str) -> str:
        """Key of the coordinator's ForceCommand to agent ``agent_id`` (centralized mode)."""
        return f"{self.root}/coord/{validate_agent_id(agent_id)}/command"

    @property
    def all_forces(self) -> str:
        """``.../agent/*/force``: every agent's force."""
        return f"{self.root}/agent/*/force"

    @property
    def all_hardware(self) -> str:
        """``.../agent/*/hardware``: every agent's hardware declaration."""
        return f"{self.root}/agent/*/hardware"

    @property
    def all_alive(self) -> str:
        """``.../agent/*/alive``: every agent's liveliness token."""
        return f"{self.root}/agent/*/alive"

    @property
    def all_telemetry(self) -> str:
        """``.../agent/*/telemetry``: every agent's telemetry."""
        return f"{self.root}/agent/*/telemetry"

    @property
    def all_attachments(self) -> str:
        """``.../agent/*/attachment``: every agent's measured attachment point."""
        return f"{self.root}/agent/*/attachment"

    @property
    def all_commands(self) -> str:
        """``.../coord/*/command``: every coordinator command (e.g. for a recorder)."""
        return f"{self.root}/coord/*/command"

    def agent_id_from_key(self, key: str) -> str:
        """The ``<id>`` chunk of a per-agent key of this run.

        Accepts ``eciton/<run>/agent/<id>/{hardware,force,alive,telemetry,attachment}`` and
        ``eciton/<run>/coord/<id>/command``; raises ValueError for anything else, including
        another run's key and a wildcard id.
        """
        parts = str(key).split("/")
        if len(parts) != 5 or parts[0] != PREFIX or parts[1] != self.run:
            raise ValueError(f"{key!r} is not a per-agent key of run {self.run!r}")
        section, agent_id, suffix = parts[2], parts[3], parts[4]
        if not (
            (section == "agent" and suffix in AGENT_SUFFIXES)
            or (section == "coord" and suffix in COORD_SUFFIXES)
        ):
            raise ValueError(f"{key!r} is not a per-agent key of run {self.run!r}")
        try:
            return validate_agent_id(agent_id)
        except ValueError as exc:
            raise ValueError(f"{key!r}: {exc}") from None
