"""Who is taking part: the agents' tokens and hardware declarations, and who was refused.

An agent takes part (is a *member*) while its liveliness token is present and the plant holds
its hardware declaration (bus.messages.AgentHardware: mounting point r, rated force f_max). The
declaration may arrive before the token (an agent publishes it first), after it (the two reach
the plant on different threads) or again later (agents re-publish it until they see their
`join`): a declaration without a token is held until its token comes, an identical repeat is
ignored, and a different one for an id already declared is refused (`redeclared`): the first
declaration holds for the whole run, so no process can move an agent's mounting point.

Each member has a *claimant*: the session (its Zenoh id, the ``sender`` the bus reads from a
sample's attachment) whose declaration made it a member. While the member's token is present,
whatever comes for its id from another session (a second process started with the same id) is
refused as `duplicate_id` and reported once per id (a `duplicate_id` event): the first claimant
keeps the id. Zenoh reports one token per key, whichever sessions declare it, so the second
claimant's token adds nothing and its going takes nothing away. Once the token goes the claim
ends, and the next session to declare (an agent restarted) is the new claimant.

Zenoh's callback threads call on_alive, on_hardware and refuse with the plant's lock held; the
driving loop applies the changes at a tick boundary (apply): a join or a leave is recorded, a
leave drops the agent's force, each refused id is reported once per reason (`intruder` when it
had no live token). ``dropped`` says, for each agent gone, why (it left, or its forces went
stale). A token that does not declare within ``declare_timeout`` is never a member: nobody waits
for it, and it is reported once (`silent_token`).
"""

from __future__ import annotations

import threading
import time
from collections import Counter

from bus.messages import AgentHardware
from plant.core import PlantCore
from plant.outlets import EventLog

NO_TOKEN = "no_token"  # from an id whose token is not present (and never was, or came back)
AFTER_LEAVE = "after_leave"  # from an agent whose token went: in flight when it left
UNDECLARED = "undeclared"  # from a live token whose hardware declaration the plant has not got
REDECLARED = "redeclared"  # a second, different declaration for an id already declared
DUPLICATE_ID = "duplicate_id"  # for a member's id, from a session other than its claimant's


class Presence:
    """The members, the tokens, the declarations, and what was refused and why."""

    def __init__(
        self,
        cond: threading.Condition,
        core: PlantCore,
        events: EventLog,
        declare_timeout: float = 1.0,
    ) -> None:
        self.cond = cond
        self.core = core
        self.events = events
        self.declare_timeout = declare_timeout  # [s] wall
        # Shared with the Zenoh callbacks, guarded by cond:
        self.tokens: set[str] = set()  # ids whose liveliness token is present
        self.hardware: dict[str, AgentHardware] = {}  # accepted declarations, for the run
        self.held: dict[str, AgentHardware] = {}  # declarations waiting for their token
        self.held_sender: dict[str, str] = {}  # id without token -> its first declarer's session
        self.claimant: dict[str, str] = {}  # member -> the session whose declaration counted it
        self.live: set[str] = set()  # members: token present and declared
        self.left: set[str] = set()  # agents whose token went, until they come back
        self.changes: list[tuple[str, bool]] = []  # (agent_id, member) not applied yet
        self.undeclared_since: dict[str, float] = {}  # token without declaration -> since
        self.rejected: Counter[str] = Counter()  # reason -> messages refused
        self.intruders: dict[str, Counter[str]] = {}  # id without token -> reason -> count
        self.duplicates: dict[str, Counter[str]] = {}  # claimed id -> message type -> count
        # (agent_id, reason, message type, sender)
        self._to_report: list[tuple[str, str, str, str]] = []
        self._reported: set[tuple[str, str]] = set()
        # The loop's only:
        self.seen: dict[str, float] = {}  # agent -> sim time it first joined
        self.dropped: dict[str, str] = {}  # agent -> why, while it is gone
        self.silent: set[str] = set()  # tokens reported as never declaring

    # --- Zenoh callbacks (the caller holds cond) ------------------------------------------
    def on_alive(self, agent_id: str, alive: bool) -> None:
        """A liveliness token appeared or went."""
        if alive:
            if agent_id in self.tokens:
                return  # already present: Zenoh reports a key's token once
            self.tokens.add(agent_id)
            self.left.discard(agent_id)
            held = self.held.pop(agent_id, None)
            if held is not None and agent_id not in self.hardware:
                self.hardware[agent_id] = held
            sender = self.held_sender.pop(agent_id, None)
            if agent_id in self.hardware:
                if sender is not None:
                    self.claimant[agent_id] = sender
                self._member(agent_id, True)
            else:
                self.undeclared_since[agent_id] = time.monotonic()
        else:
            self.tokens.discard(agent_id)
            self.undeclared_since.pop(agent_id, None)
            self.claimant.pop(agent_id, None)  # the claim ends with the token
            self.held_sender.pop(agent_id, None)
            self.left.add(agent_id)
            if agent_id in self.live:
                self._member(agent_id, False)

    def on_hardware(self, msg: AgentHardware, sender: str = "") -> None:
        """A hardware declaration from session ``sender``: accepted, held for its token,
        ignored or refused."""
        agent_id = msg.agent_id
        if not self.from_claimant(agent_id, sender, "AgentHardware"):
            return  # a second session claiming a member's id
        known = self.hardware.get(agent_id)
        if known is not None and known != msg:
            self.refuse(agent_id, REDECLARED, "AgentHardware")
            return  # the first declaration holds
        if agent_id not in self.tokens:
            self.held_sender.setdefault(agent_id, sender)  # the first declarer claims the id
            if known is None:
                self.held.setdefault(agent_id, msg)  # the token usually follows at once
            return
        self.claimant.setdefault(agent_id, sender)
        if known is not None:
            return  # a repeat is no news
        self.hardware[agent_id] = msg
        self.undeclared_since.pop(agent_id, None)
        self._member(agent_id, True)

    def from_claimant(self, agent_id: str, sender: str, what: str) -> bool:
        """False (and counted) if a message for ``agent_id`` comes from a session other than
        the one that claimed the id while its token is present."""
        claimant = self.claimant.get(agent_id)
        if claimant is None or sender == claimant or agent_id not in self.tokens:
            return True
        self.refuse(agent_id, DUPLICATE_ID, what, sender)
        return False

    def admit(self, agent_id: str, what: str, sender: str | None = None) -> bool:
        """May a message (``what``: its type) of ``agent_id`` from session ``sender`` act (None:
        any session)? If not, it is counted."""
        if agent_id in self.live:
            return sender is None or self.from_claimant(agent_id, sender, what)
        if agent_id in self.tokens:
            self.refuse(agent_id, UNDECLARED, what)
        elif agent_id in self.left:
            self.refuse(agent_id, AFTER_LEAVE, what)
        else:
            self.refuse(agent_id, NO_TOKEN, what)
        return False

    def admit_status(self, agent_id: str, sender: str = "") -> bool:
        """May a telemetry message (status only, it moves nothing) of ``agent_id`` from session
        ``sender`` be counted? From a live token (also before its declaration is in), from the
        session whose declaration waits for its token (Zenoh may hand the plant a put before
        the token declared ahead of it) and the last one of an agent that has just left; from
        anyone else it is refused (no_token), and so is a second session's for a member's id
        (duplicate_id)."""
        if not self.from_claimant(agent_id, sender, "AgentTelemetry"):
            return False
        if agent_id in self.tokens or agent_id in self.left:
            return True
        if agent_id in self.held_sender and self.held_sender[agent_id] == sender:
            return True
        return self.admit(agent_id, "AgentTelemetry")

    def refuse(self, agent_id: str, reason: str, what: str, sender: str = "") -> None:
        """Count a refused message; reported in the record once per (id, reason)."""
        self.rejected[reason] += 1
        if reason == NO_TOKEN:
            self.intruders.setdefault(agent_id, Counter())[what] += 1
        elif reason == DUPLICATE_ID:
            self.duplicates.setdefault(agent_id, Counter())[what] += 1
        if (agent_id, reason) not in self._reported:
            self._reported.add((agent_id, reason))
            self._to_report.append((agent_id, reason, what, sender))

    def _member(self, agent_id: str, member: bool) -> None:
        if member:
            self.live.add(agent_id)
        else:
            self.live.discard(agent_id)
        self.changes.append((agent_id, member))
        self.cond.notify_all()

    # --- the loop ---------------------------------------------------------------------------
    def live_now(self) -> set[str]:
        """A copy of the members."""
        with self.cond:
            return set(self.live)

    def apply(self, final: bool = False) -> list[str]:
        """Apply the changes since the last call; returns the agents that left, in order.

        ``final`` (once the run is over): every token still without a declaration is silent,
        however recent, since it never took part.
        """
        with self.cond:
            changes, self.changes = self.changes, []
            reports, self._to_report = self._to_report, []
            hardware = dict(self.hardware)
            claimants = dict(self.claimant)
            silent = self._silent_tokens(final)
        gone = []
        for agent_id, member in changes:
            if member:
                first = agent_id not in self.seen
                self.seen.setdefault(agent_id, self.core.t)
                self.dropped.pop(agent_id, None)
                hw = hardware[agent_id]
                self.events.emit(
                    "join",
                    agent_id,
                    "first join" if first else "rejoined",
                    r_x=hw.r[0],
                    r_y=hw.r[1],
                    f_max=hw.f_max,
                )
            else:
                self.core.drop(agent_id)
                self.dropped[agent_id] = "left"
                gone.append(agent_id)
                self.events.emit("leave", agent_id, "liveliness token withdrawn")
        for agent_id, reason, what, sender in reports:
            if reason == DUPLICATE_ID:
                self.events.emit(
                    DUPLICATE_ID,
                    agent_id,
                    f"a second session claims {agent_id}: its {what} refused, the first "
                    "claimant kept",
                    reason=reason,
                    type=what,
                    session=sender,
                    claimant=claimants.get(agent_id, ""),
                )
                continue
            kind = "intruder" if reason == NO_TOKEN else "refused"
            self.events.emit(kind, agent_id, f"{what} refused: {reason}", reason=reason, type=what)
        for agent_id in silent:
            self.events.emit(
                "silent_token",
                agent_id,
                "token without a hardware declaration"
                + ("" if final else f" for {self.declare_timeout:g} s")
                + ": not a member, not waited for",
            )
        return gone

    def _silent_tokens(self, final: bool = False) -> list[str]:
        """Tokens past the declaration bound (all of them if ``final``), not reported yet (the
        caller holds cond)."""
        if not self.undeclared_since:
            return []
        limit = float("inf") if final else time.monotonic() - self.declare_timeout
        out = [a for a, since in sorted(self.undeclared_since.items()) if since <= limit]
        for a in out:
            del self.undeclared_since[a]
        self.silent.update(out)
        return out

    @property
    def pending(self) -> bool:
        """Something for apply() to do (the caller holds cond)."""
        return bool(self.changes or self._to_report or self.undeclared_since)

    def went_stale(self, agent_id: str, timeout: float) -> None:
        """Real time: the agent's force expired without a new one."""
        self.dropped[agent_id] = "stale"
        self.events.emit("stale", agent_id, f"no force for {timeout:g} s")

    def force_arrived(self, agent_id: str) -> None:
        """Real time: a force of the agent acts; if it had gone stale, it has recovered."""
        if self.dropped.get(agent_id) == "stale":
            del self.dropped[agent_id]
            self.events.emit("recovered", agent_id, "forces arrive again")
