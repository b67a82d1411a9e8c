"""A minimal Eciton agent written from bus/PROTOCOL.md alone: an example for other languages.

It imports only the standard library, `zenoh` and `msgpack`, nothing of this repository, so it
shows everything an agent in another language must do (section numbers are PROTOCOL.md's):

- open a Zenoh client session to the plant's endpoint with the session defaults (section 8);
- subscribe to `plant/state` and `plant/events` (section 3), publish its AgentHardware (the
  mounting point `r`, the rated force `f_max`) on `agent/<id>/hardware`, then declare the
  liveliness token `agent/<id>/alive`; repeat the declaration until the plant's `join` event
  names this agent: from then on the plant counts it in ("Joining", section 7);
- answer every PlantState with one AgentForce tagged with the state's `seq`, here a constant
  force `f`, which the plant applies at the declared `r` (sections 4 and 5, "Lockstep" and
  "Real time" in section 7);
- leave on the plant's `end` event or on SIGTERM: stop answering, undeclare the token, then the
  subscribers, close the session ("Leaving", section 7).

tests/integration/test_protocol_conformance.py runs it against a real plant. Usage:

    python foreign_agent.py RUN tcp/127.0.0.1:7447 AGENT_ID --mount 0.2 0.0 --force 1.0 -0.5 \
        [--fmax 2.0]
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import re
import signal
import threading
import time

import msgpack
import zenoh

NAME = re.compile(r"[A-Za-z0-9_-]+")  # run names and agent ids (section 2)
MAX_PAYLOAD = 4096  # bytes (section 4)
SCHEMA = 2  # the "v" of every message (section 4)
DECLARE_EVERY = 0.25  # [s] wall: the hardware declaration is repeated until the plant's join
WAIT_S = 10.0  # bound on the waits: for the plant to be reachable, for the session to close

log = logging.getLogger("foreign_agent")


def session_config(endpoint: str) -> zenoh.Config:
    """A client that connects to the plant only (section 8); a client listens nowhere."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("connect/timeout_ms", str(int(WAIT_S * 1000)))  # the plant may be late
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", "1000")
    conf.insert_json5("transport/unicast/lowlatency", "true")
    conf.insert_json5("transport/unicast/qos/enabled", "false")
    return conf


def decode(payload: bytes, type_name: str) -> dict | None:
    """The map of a schema-2 message of `type_name`, or None to drop it (sections 4 and 6)."""
    if len(payload) > MAX_PAYLOAD:
        return None
    try:
        msg = msgpack.unpackb(payload, raw=False)
    except (ValueError, TypeError, msgpack.UnpackException):  # also trailing bytes, bad UTF-8
        return None
    if not isinstance(msg, dict) or msg.get("v") != SCHEMA or msg.get("type") != type_name:
        return None
    return msg


def run_agent(session: zenoh.Session, args: argparse.Namespace, leave: queue.SimpleQueue) -> None:
    """Join the run, answer every state until a reason to leave is put in `leave` (the end
    event here, a signal in main()), then undeclare everything."""
    base = f"eciton/{args.run}"
    stop = threading.Event()  # set when leaving: no answer after it
    force_pub = session.declare_publisher(f"{base}/agent/{args.agent_id}/force")
    hardware_pub = session.declare_publisher(f"{base}/agent/{args.agent_id}/hardware")
    hardware = msgpack.packb(
        {
            "v": SCHEMA,
            "type": "AgentHardware",
            "agent_id": args.agent_id,
            "r": list(args.mount),  # floats, also for whole values (section 4)
            "f_max": args.fmax,  # None (nil): unlimited
        }
    )
    joined = threading.Event()  # the plant's join event for this agent has come
    answering = threading.Lock()  # held while an answer is being sent

    def on_state(sample: zenoh.Sample) -> None:  # on a Zenoh thread: keep it short
        received = time.monotonic()
        state = decode(sample.payload.to_bytes(), "PlantState")
        seq = None if state is None else state.get("seq")
        if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
            return
        with answering:
            if stop.is_set():
                return  # leaving: no answer may follow the token's withdrawal
            now = time.monotonic()
            force = {
                "v": SCHEMA,
                "type": "AgentForce",
                "agent_id": args.agent_id,
                "seq": seq,
                "f": list(args.force),  # floats, also for whole values (section 4)
                "t_agent": now,
                "dwell": now - received,
            }
            force_pub.put(msgpack.packb(force))

    def on_event(sample: zenoh.Sample) -> None:
        event = decode(sample.payload.to_bytes(), "PlantEvent")
        if event is None:
            return
        if event.get("kind") == "end":
            leave.put(f"the plant ended the run: {event.get('detail', '')}")
        elif event.get("kind") == "join" and event.get("agent_id") == args.agent_id:
            joined.set()

    # Subscribers first, token last: the first state that counts this agent in must find its
    # subscriber known. The plant's force subscriber needs no wait: it was declared before the
    # plant's first state, which reaches us over the same link.
    # The declaration goes before the token; it is repeated until the join event says the plant
    # holds it (a put reaches only the subscribers already known, section 7 "Delivery").
    state_sub = session.declare_subscriber(f"{base}/plant/state", on_state)
    events_sub = session.declare_subscriber(f"{base}/plant/events", on_event)
    hardware_pub.put(hardware)
    token = session.liveliness().declare_token(f"{base}/agent/{args.agent_id}/alive")
    log.info("agent %s declared itself to run %s", args.agent_id, args.run)

    reason = None
    while reason is None:  # until the end event or a signal; a bounded wait each time
        try:
            reason = leave.get(timeout=DECLARE_EVERY)
        except queue.Empty:
            if not joined.is_set():
                hardware_pub.put(hardware)
    log.info("leaving: %s", reason)

    with answering:  # an answer in progress goes out before the token is withdrawn
        stop.set()
        token.undeclare()
    for declared in (state_sub, events_sub, force_pub, hardware_pub):  # before close (section 7)
        declared.undeclare()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="run name, [A-Za-z0-9_-]+")
    parser.add_argument("endpoint", help="the plant's Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("agent_id", help="this agent's id, [A-Za-z0-9_-]+")
    parser.add_argument(
        "--mount", nargs=2, type=float, required=True, metavar=("RX", "RY"),
        help="true mounting point r, object frame [m]",
    )  # fmt: skip
    parser.add_argument(
        "--force", nargs=2, type=float, required=True, metavar=("FX", "FY"),
        help="constant force f, object frame [N]",
    )  # fmt: skip
    parser.add_argument(
        "--fmax", type=float, default=None, metavar="F",
        help="rated force [N] declared to the plant, which never applies more (default: none)",
    )  # fmt: skip
    args = parser.parse_args()
    if args.fmax is not None and not (math.isfinite(args.fmax) and args.fmax > 0):
        parser.error("--fmax must be a positive force")
    if not (NAME.fullmatch(args.run) and NAME.fullmatch(args.agent_id)):
        parser.error("the run name and the agent id must match [A-Za-z0-9_-]+")
    if not all(math.isfinite(x) for x in (*args.mount, *args.force)):
        parser.error("the mounting point and the force must be finite")
    logging.basicConfig(level=logging.INFO, format="%(name)s %(levelname)s %(message)s")

    # A signal handler runs between two bytecodes of the main thread: it takes no lock (an
    # Event's could be held by the wait it interrupted), it only puts into a SimpleQueue,
    # which is safe there.
    leave: queue.SimpleQueue = queue.SimpleQueue()

    def on_signal(signum: int, _frame: object) -> None:
        leave.put(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    session = zenoh.open(session_config(args.endpoint))
    try:
        run_agent(session, args, leave)
    finally:
        closer = threading.Thread(target=session.close, daemon=True)  # close() has no timeout
        closer.start()
        closer.join(WAIT_S)
    if closer.is_alive():
        log.warning("the session did not close within %.0f s", WAIT_S)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
