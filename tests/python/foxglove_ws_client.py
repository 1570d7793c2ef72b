#!/usr/bin/env python3
"""A foreign client of a Foxglove WebSocket server, as Foxglove itself would connect.

    python3 tests/python/foxglove_ws_client.py --url ws://127.0.0.1:8765 \\
        --topic T [--topic T ...] --seconds S [--subprotocol P ...]

Written against the Foxglove WebSocket protocol spec (github.com/foxglove/ws-protocol,
docs/spec.md), not against this project's code. It connects (retrying for up to 10 s while
the connection is refused), reads the server's "serverInfo" and "advertise" messages
(several advertise messages are fine; "unadvertise" drops channels), subscribes to every
channel whose topic is exactly one of the requested topics as soon as it is advertised,
waits up to 5 s for all requested topics to be advertised (those still not advertised then
are "missing"), then counts the binary message-data frames for S more seconds. Message
data frame: byte 0 = opcode 0x01, uint32 LE subscription id, uint64 LE timestamp (ns),
payload. Other binary opcodes (0x02 time, ...) are ignored.

Subprotocols: it offers "foxglove.sdk.v1" and "foxglove.websocket.v1" by default. The
Rust `foxglove` SDK server (0.30) negotiates only "foxglove.sdk.v1" / "foxglove.sdk.v1.1"
and answers HTTP 400 to a client offering only "foxglove.websocket.v1"; older servers
(foxglove_bridge before the SDK, the ws-protocol reference servers) speak only
"foxglove.websocket.v1". Both carry the same messages. "foxglove.sdk.v1.1" (schemas in a
separate table) is not offered. --subprotocol (repeatable) replaces the offer.

It prints ONE JSON document on stdout:

    {"server_name": str | null, "subprotocol": str | null (the negotiated one),
     "advertised": [topics advertised at the end, sorted],
     "missing": [requested topics not advertised at the end of the 5 s wait; one advertised
                 later is still subscribed and counted, but stays missing],
     "topics": {requested topic: {"count": n, "rate_hz": float, "arrival_rate_hz": float,
                                  "first": JSON | null,
                                  "schema_name": str | null, "encoding": str | null,
                                  "decode_errors": n, "seq_breaks": n, "seq_span": n}},
     "status": [the text of the server's "status" messages, at most 20],
     ["error": "text", only when something went wrong]}

- "rate_hz": (count - 1) / seconds from the first to the last frame of that topic by the
  frames' own timestamps (the server's log time): the rate the view served, whatever
  this client's own speed. 0 with fewer than 2 frames (count - 1 intervals span that
  time).
- "arrival_rate_hz": the same by local arrival times: what this client kept up with (on
  a loaded machine, it falls behind before the server does).
- "first": the first payload, decoded as JSON when the channel's encoding is "json" (null
  otherwise, or when it is not JSON).
- "decode_errors": payloads of a "json" channel that are not UTF-8 JSON.
- "seq_breaks": frames whose payload's "seq" is not the previous frame's plus one (a
  message lost, repeated or reordered between the publisher and this client); "seq_span":
  the last "seq" minus the first. Both 0 for a topic without a numeric "seq".

Exit status: 0 when it connected, got serverInfo, negotiated a subprotocol, every
requested topic was advertised and nothing else went wrong (the server closing the
connection, a text message that is not JSON...); 1 otherwise, with "error" saying why
(the JSON is printed in every case); 2 for a usage error or a missing websockets module.
Every wait is bounded: it ends within S + 20 s, a watchdog thread making sure of it.
Requires: python3 -m pip install websockets
"""

import argparse
import asyncio
import json
import os
import struct
import sys
import threading
import time

try:
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed, InvalidStatus
except ImportError as exc:  # pragma: no cover - depends on the machine
    print(
        f"foxglove_ws_client.py: error: the websockets Python module is missing ({exc}); "
        "install it with: python3 -m pip install websockets",
        file=sys.stderr,
    )
    sys.exit(2)

DEFAULT_SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
CONNECT_WINDOW_S = 10.0  # keep retrying a refused connection this long
ADVERTISE_WAIT_S = 5.0  # requested topics not advertised by then are missing
CLOSE_TIMEOUT_S = 1.0  # closing handshake; the close is awaited at most 0.5 s more
RETRY_DELAY_S = 0.2
MAX_STATUS = 20

OP_MESSAGE_DATA = 0x01
MESSAGE_DATA_HEADER = struct.Struct("<BIQ")  # opcode, subscription id, timestamp ns


def describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def decode_json(payload: bytes):
    """Strict JSON: UTF-8, no NaN/Infinity (a browser's JSON.parse refuses them)."""

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(payload.decode("utf-8"), parse_constant=refuse)


class Session:
    """What one connection saw, and the handling of each server message."""

    def __init__(self, requested):
        self.requested = list(dict.fromkeys(requested))  # de-duplicated, in order
        self.errors = []
        self.server_name = None
        self.got_server_info = False
        self.subprotocol = None
        self.channels = {}  # channel id -> advertised channel (dict)
        self.subscribed_channels = set()  # channel ids already subscribed
        self.subscriptions = {}  # subscription id -> topic
        self.next_subscription_id = 1
        self.missing = None  # set at the end of the advertisement wait
        self.status = []
        self.all_advertised = asyncio.Event()
        self.topics = {
            topic: {
                "count": 0,
                "first": None,
                "schema_name": None,
                "encoding": None,
                "decode_errors": 0,
                "_first_at": None,
                "_last_at": None,
                "_first_stamp_ns": None,
                "_last_stamp_ns": None,
                "seq_breaks": 0,
                "_first_seq": None,
                "_last_seq": None,
            }
            for topic in self.requested
        }

    def advertised_topics(self):
        return {channel.get("topic") for channel in self.channels.values()}

    def update_all_advertised(self):
        if set(self.requested) <= self.advertised_topics():
            self.all_advertised.set()
        else:
            self.all_advertised.clear()

    async def handle_text(self, ws, text):
        try:
            message = json.loads(text)
        except ValueError as exc:
            self.errors.append(f"a text message is not JSON ({describe(exc)}): {text[:200]!r}")
            return
        if not isinstance(message, dict):
            self.errors.append(f"a text message is not a JSON object: {text[:200]!r}")
            return
        op = message.get("op")
        if op == "serverInfo":
            self.got_server_info = True
            self.server_name = message.get("name")
        elif op == "advertise":
            await self.handle_advertise(ws, message.get("channels") or [])
        elif op == "unadvertise":
            for channel_id in message.get("channelIds") or []:
                self.channels.pop(channel_id, None)
            self.update_all_advertised()
        elif op == "status":
            if len(self.status) < MAX_STATUS:
                self.status.append(str(message.get("message")))
        # Other operations (removeStatus, advertiseServices, parameterValues, ...) are not
        # needed here.

    async def handle_advertise(self, ws, channels):
        new_subscriptions = []
        for channel in channels:
            if not isinstance(channel, dict) or "id" not in channel:
                self.errors.append(f"an advertised channel has no id: {channel!r}")
                continue
            channel_id = channel["id"]
            self.channels[channel_id] = channel
            topic = channel.get("topic")
            if topic not in self.topics or channel_id in self.subscribed_channels:
                continue
            entry = self.topics[topic]
            if entry["encoding"] is None:
                entry["encoding"] = channel.get("encoding")
                entry["schema_name"] = channel.get("schemaName")
            subscription_id = self.next_subscription_id
            self.next_subscription_id += 1
            self.subscribed_channels.add(channel_id)
            self.subscriptions[subscription_id] = topic
            new_subscriptions.append({"id": subscription_id, "channelId": channel_id})
        if new_subscriptions:
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": new_subscriptions}))
        self.update_all_advertised()

    def handle_binary(self, data):
        if len(data) < 1 or data[0] != OP_MESSAGE_DATA:
            return  # time (0x02), service call response, ...: not counted
        if len(data) < MESSAGE_DATA_HEADER.size:
            self.errors.append(f"a message data frame has only {len(data)} bytes")
            return
        _, subscription_id, timestamp_ns = MESSAGE_DATA_HEADER.unpack_from(data)
        topic = self.subscriptions.get(subscription_id)
        if topic is None:
            return  # not one of ours
        entry = self.topics[topic]
        now = time.monotonic()
        entry["count"] += 1
        if entry["_first_at"] is None:
            entry["_first_at"] = now
        entry["_last_at"] = now
        if entry["_first_stamp_ns"] is None:
            entry["_first_stamp_ns"] = timestamp_ns
        entry["_last_stamp_ns"] = timestamp_ns
        if entry["encoding"] == "json":
            payload = data[MESSAGE_DATA_HEADER.size :]
            try:
                decoded = decode_json(payload)
            except ValueError:
                entry["decode_errors"] += 1
            else:
                seq = decoded.get("seq") if isinstance(decoded, dict) else None
                if isinstance(seq, int) and not isinstance(seq, bool):
                    if entry["_last_seq"] is None:
                        entry["_first_seq"] = seq
                    elif seq != entry["_last_seq"] + 1:
                        entry["seq_breaks"] += 1
                    entry["_last_seq"] = seq
                if entry["count"] == 1:
                    entry["first"] = decoded

    async def receive(self, ws):
        """Handles every server message until the connection ends."""
        async for message in ws:
            if isinstance(message, str):
                await self.handle_text(ws, message)
            else:
                self.handle_binary(message)

    def document(self):
        topics = {}
        for topic, entry in self.topics.items():
            count = entry["count"]
            span = (entry["_last_at"] - entry["_first_at"]) if count >= 2 else 0.0
            stamped_span = (
                (entry["_last_stamp_ns"] - entry["_first_stamp_ns"]) * 1e-9 if count >= 2 else 0.0
            )
            topics[topic] = {
                "count": count,
                "rate_hz": round((count - 1) / stamped_span, 3) if stamped_span > 0 else 0.0,
                "arrival_rate_hz": round((count - 1) / span, 3) if span > 0 else 0.0,
                "first": entry["first"],
                "schema_name": entry["schema_name"],
                "encoding": entry["encoding"],
                "decode_errors": entry["decode_errors"],
                "seq_breaks": entry["seq_breaks"],
                "seq_span": (
                    entry["_last_seq"] - entry["_first_seq"] if entry["_first_seq"] is not None else 0
                ),
            }
        missing = self.missing
        if missing is None:  # the wait never finished: judge by what is advertised now
            advertised = self.advertised_topics()
            missing = [topic for topic in self.requested if topic not in advertised]
        doc = {
            "server_name": self.server_name,
            "subprotocol": self.subprotocol,
            "advertised": sorted(t for t in self.advertised_topics() if isinstance(t, str)),
            "missing": missing,
            "topics": topics,
            "status": self.status,
        }
        if self.errors:
            doc["error"] = "; ".join(self.errors)
        return doc

    def ok(self):
        return not self.errors and not self.document()["missing"]


async def open_connection(url, subprotocols, deadline):
    """Connects, retrying while refused (or otherwise failing at the socket level)."""
    last = None
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise ConnectionError(
                f"could not connect to {url} within {CONNECT_WINDOW_S:g} s: {describe(last)}"
            )
        try:
            return await connect(
                url,
                subprotocols=subprotocols,
                open_timeout=max(remaining, 0.1),
                close_timeout=CLOSE_TIMEOUT_S,
                ping_interval=None,  # the run is short; keep the exchange to the protocol
                max_size=None,  # a message may be large (point clouds, meshes...)
                compression=None,
                proxy=None,  # loopback test tool: never go through a proxy
            )
        except OSError as exc:  # refused, reset, timed out: the server may be starting
            last = exc
            await asyncio.sleep(min(RETRY_DELAY_S, max(deadline - time.monotonic(), 0)))


async def run(session, args):
    start = time.monotonic()
    try:
        ws = await open_connection(
            args.url, args.subprotocol, start + CONNECT_WINDOW_S
        )
    except InvalidStatus as exc:
        session.errors.append(
            f"{describe(exc)} (the server refused the handshake; offered subprotocols: "
            f"{', '.join(args.subprotocol)})"
        )
        return
    except Exception as exc:
        session.errors.append(describe(exc))
        return

    session.subprotocol = ws.subprotocol
    if ws.subprotocol is None:
        session.errors.append("the server negotiated no subprotocol")
    receiver = asyncio.create_task(session.receive(ws))
    try:
        # Wait for every requested topic (or 5 s), unless the connection ends first.
        waiter = asyncio.create_task(session.all_advertised.wait())
        await asyncio.wait(
            {waiter, receiver},
            timeout=ADVERTISE_WAIT_S,
            return_when=asyncio.FIRST_COMPLETED,
        )
        waiter.cancel()
        advertised = session.advertised_topics()
        session.missing = [t for t in session.requested if t not in advertised]
        if not receiver.done():
            await asyncio.wait({receiver}, timeout=args.seconds)
        if not session.got_server_info:
            session.errors.append("no serverInfo message received")
        if receiver.done():
            exc = receiver.exception()
            if isinstance(exc, ConnectionClosed):
                session.errors.append(f"the server closed the connection: {describe(exc)}")
            elif exc is not None:
                session.errors.append(describe(exc))
            else:
                session.errors.append("the server closed the connection")
    finally:
        receiver.cancel()
        try:
            await asyncio.wait_for(ws.close(), CLOSE_TIMEOUT_S + 0.5)
        except Exception:
            pass  # closing is best effort; what was seen is already recorded


class Output:
    """Prints the document exactly once, from the main path or from the watchdog."""

    def __init__(self):
        self._lock = threading.Lock()
        self._done = False

    def emit(self, doc):
        with self._lock:
            if self._done:
                return False
            self._done = True
            sys.stdout.write(json.dumps(doc, indent=2) + "\n")
            sys.stdout.flush()
            return True


def main(argv=None):
    parser = argparse.ArgumentParser(
        description="Subscribe to topics of a Foxglove WebSocket server; print one JSON summary."
    )
    parser.add_argument("--url", default="ws://127.0.0.1:8765", help="server URL")
    parser.add_argument(
        "--topic", action="append", required=True, help="topic to subscribe to (repeatable)"
    )
    parser.add_argument(
        "--seconds", type=float, required=True, help="how long to count messages"
    )
    parser.add_argument(
        "--subprotocol",
        action="append",
        help=f"subprotocol to offer (repeatable; default: {', '.join(DEFAULT_SUBPROTOCOLS)})",
    )
    args = parser.parse_args(argv)
    if args.seconds < 0:
        parser.error("--seconds must not be negative")
    if not args.subprotocol:
        args.subprotocol = list(DEFAULT_SUBPROTOCOLS)

    output = Output()
    # Normally: connect <= 10.1 s, advertisement wait <= 5 s, counting S, close <= 1.5 s.
    # The asyncio timeout ends a run that overstays (cancelling it can still take the
    # 1.5 s close: S + 19 s at worst); the watchdog thread is the last resort.
    budget = args.seconds + CONNECT_WINDOW_S + ADVERTISE_WAIT_S + 2.5
    hard_limit = args.seconds + 19.5
    sessions = []

    def watchdog():
        message = f"watchdog: still running after {hard_limit:g} s"
        try:
            doc = sessions[0].document()
            doc["error"] = "; ".join(filter(None, [doc.get("error"), message]))
        except Exception:  # the session is being changed by the other thread
            doc = {"error": message}
        output.emit(doc)
        os._exit(1)

    timer = threading.Timer(hard_limit, watchdog)
    timer.daemon = True
    timer.start()

    async def body():
        session = Session(args.topic)
        sessions.append(session)
        try:
            await asyncio.wait_for(run(session, args), timeout=budget)
        except asyncio.TimeoutError:
            session.errors.append(f"timed out after {budget:g} s")
        return session

    session = asyncio.run(body())
    timer.cancel()
    output.emit(session.document())
    return 0 if session.ok() else 1


if __name__ == "__main__":
    sys.exit(main())
