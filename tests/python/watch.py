#!/usr/bin/env python3
"""A foreign Zenoh peer that watches a running rehabexos system, as a user would.

    python3 tests/python/watch.py tcp/127.0.0.1:7448 3 [--expect J1,plant] [--prefix rehabexos]

It connects (peer mode, multicast scouting off, one explicit connect endpoint), waits until
the liveliness tokens of the expected processes are listed (`<prefix>/alive/**`), then
subscribes to `<prefix>/**` for the given number of seconds, counting every key and
parsing the JSON status samples (`<prefix>/<joint>/status`, `<prefix>/plant/status`,
`<prefix>/supervisor/status`), queries `<prefix>/**/info` and parses the JSON replies, and
lists the liveliness tokens again. It prints one JSON object summarising what it saw on
stdout. On any failure (cannot connect, an expected process never seen, a status or info
that is not JSON or not announced as JSON, no status or no info from an expected
process) it still prints the summary, then writes one `watch.py: error: ...` line per
failure on stderr and exits with status 1. Every wait is bounded; a watchdog ends the
script with status 2 if something hangs anyway. Status 3: the `zenoh` module is missing.

Requires the Python client: python3 -m pip install eclipse-zenoh==1.10.2
"""

import argparse
import json
import os
import sys
import threading
import time

INSTALL_HINT = "python3 -m pip install eclipse-zenoh==1.10.2"

try:
    import zenoh
except ImportError as exc:  # pragma: no cover - depends on the machine
    print(
        f"watch.py: error: the zenoh Python module is missing ({exc}); install it with: {INSTALL_HINT}",
        file=sys.stderr,
    )
    sys.exit(3)

# Fields copied from the last status sample into the summary (the rest is in "last").
PLANT_STATUS_FIELDS = ("state", "scenario", "mode", "tick", "time_s", "ticks_planned", "overruns")
AGENT_STATUS_FIELDS = (
    "joint",
    "status",
    "law",
    "timing_mode",
    "sensor_seq",
    "sensor_tick",
    "plant_time_s",
    "tau_s_nm",
    "tau_m_nm",
    "faults_active",
    "faults_latched",
)


def zenoh_version():
    try:
        from importlib.metadata import version

        return version("eclipse-zenoh")
    except Exception:  # not installed as a distribution (e.g. built from source)
        return None


def fail(failures, message):
    failures.append(message)


def parse_args():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("endpoint", help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7448")
    p.add_argument("seconds", type=float, help="how long to subscribe to <prefix>/**, seconds (0.5 .. 60)")
    p.add_argument("--prefix", default="rehabexos", help="key prefix (default: rehabexos)")
    p.add_argument(
        "--expect",
        default="",
        help="comma-separated process names that must be alive, publish a status and answer info "
        "(e.g. J1,plant); default: none required",
    )
    p.add_argument("--wait", type=float, default=15.0, help="how long to wait for the connection and the "
                   "expected liveliness tokens, seconds (default 15)")
    p.add_argument("--query-timeout", type=float, default=3.0, help="timeout of each get, seconds (default 3)")
    p.add_argument("--listen", default="tcp/127.0.0.1:0",
                   help="endpoint this peer listens on, so the other peers can connect back "
                   "(default tcp/127.0.0.1:0; 'none' to not listen)")
    args = p.parse_args()
    if not (0.5 <= args.seconds <= 60.0):
        p.error("seconds must be within 0.5 .. 60")
    if not (0.0 < args.wait <= 120.0):
        p.error("--wait must be within 0 .. 120")
    if not (0.1 <= args.query_timeout <= 30.0):
        p.error("--query-timeout must be within 0.1 .. 30")
    args.expect = [name for name in args.expect.split(",") if name]
    return args


def make_config(args):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([args.endpoint]))
    conf.insert_json5("listen/endpoints", json.dumps([] if args.listen == "none" else [args.listen]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # Fail at open, with a clear message, if the endpoint cannot be reached in time
    # (a peer otherwise keeps retrying in the background and open never fails).
    conf.insert_json5("connect/timeout_ms", str(int(args.wait * 1000)))
    conf.insert_json5("connect/exit_on_failure", "true")
    return conf


def is_json_encoding(encoding):
    return str(encoding).split(";")[0] == "application/json"


def process_of_status_key(prefix, key):
    """`<prefix>/J1/status` -> J1, `<prefix>/plant/status` -> plant; None otherwise."""
    rest = key[len(prefix) + 1:] if key.startswith(prefix + "/") else None
    if rest is None:
        return None
    chunks = rest.split("/")
    if len(chunks) == 2 and chunks[1] == "status":
        return chunks[0]
    return None


def process_of_info_key(prefix, key):
    rest = key[len(prefix) + 1:] if key.startswith(prefix + "/") else None
    if rest is None:
        return None
    chunks = rest.split("/")
    if len(chunks) == 2 and chunks[1] == "info":
        return chunks[0]
    return None


class Collector:
    """What the `<prefix>/**` subscriber saw; called on zenoh's receive thread."""

    def __init__(self, prefix):
        self.prefix = prefix
        self.lock = threading.Lock()
        self.keys = {}  # key -> {"count", "encoding"}
        self.status = {}  # process -> {"count", "encoding", "first", "last"}
        self.errors = []

    def __call__(self, sample):
        try:
            key = str(sample.key_expr)
            encoding = str(sample.encoding)
            process = process_of_status_key(self.prefix, key)
            parsed = None
            error = None
            if process is not None:
                if not is_json_encoding(sample.encoding):
                    error = f"{key}: status announced as {encoding!r}, not application/json"
                else:
                    try:
                        parsed = json.loads(sample.payload.to_string())
                    except (ValueError, UnicodeDecodeError) as exc:
                        error = f"{key}: status is not valid JSON: {exc}"
                    else:
                        if not isinstance(parsed, dict):
                            error = f"{key}: status is JSON but not an object"
                            parsed = None
            with self.lock:
                entry = self.keys.setdefault(key, {"count": 0, "encoding": encoding})
                entry["count"] += 1
                if error is not None and len(self.errors) < 20:
                    self.errors.append(error)
                if parsed is not None:
                    s = self.status.setdefault(
                        process, {"key": key, "count": 0, "encoding": encoding, "first": parsed, "last": parsed}
                    )
                    s["count"] += 1
                    s["last"] = parsed
        except Exception as exc:  # never let an exception escape into zenoh's thread
            with self.lock:
                if len(self.errors) < 20:
                    self.errors.append(f"subscriber callback: {exc!r}")

    def snapshot(self):
        with self.lock:
            return (
                {k: dict(v) for k, v in sorted(self.keys.items())},
                {k: dict(v) for k, v in sorted(self.status.items())},
                list(self.errors),
            )


def list_alive(session, prefix, timeout):
    """Keys of the liveliness tokens under `<prefix>/alive/**`."""
    alive = set()
    for reply in session.liveliness().get(f"{prefix}/alive/**", timeout=timeout):
        if reply.ok is not None:
            alive.add(str(reply.ok.key_expr))
    return sorted(alive)


def query_info(session, selector, timeout):
    """(replies by key as (encoding, text), error strings) of one get."""
    replies = {}
    errors = []
    for reply in session.get(selector, timeout=timeout):
        if reply.ok is not None:
            s = reply.ok
            replies[str(s.key_expr)] = (str(s.encoding), s.payload.to_string(), is_json_encoding(s.encoding))
        else:
            try:
                errors.append(f"{selector}: error reply: {reply.err.payload.to_string()}")
            except Exception:  # an error reply without a readable payload
                errors.append(f"{selector}: error reply")
    return replies, errors


def summarise_info(process, data):
    """The fields of an info answer a user would look at first."""
    out = {"fields": sorted(data.keys())}
    if process == "plant":
        for f in ("scenario", "joints", "period_s", "mode", "seed", "duration_s", "ticks_planned"):
            if f in data:
                out[f] = data[f]
        status = data.get("status")
        if isinstance(status, dict):
            out["status_tick"] = status.get("tick")
            out["status_state"] = status.get("state")
    else:
        for f in ("joint", "actuator", "law", "design", "friction_model", "period_s", "timing",
                  "setpoint_source", "closed_loop_spectral_radius"):
            if f in data:
                out[f] = data[f]
        gains = data.get("gains_in_force")
        if isinstance(gains, dict):
            paper = gains.get("paper")
            if isinstance(paper, dict):
                out["gains"] = {k: paper.get(k) for k in ("k1", "k2", "k3", "k4")}
            out["gains_in_force_fields"] = sorted(gains.keys())
        status = data.get("status")
        if isinstance(status, dict):
            out["status_mode"] = status.get("status")
    return out


def main():
    args = parse_args()
    prefix = args.prefix
    failures = []
    started = time.monotonic()
    summary = {
        "endpoint": args.endpoint,
        "prefix": prefix,
        "seconds": args.seconds,
        "expect": args.expect,
        "zenoh_python": zenoh_version(),
    }

    # The watchdog: the budget of every bounded step below, plus slack.
    budget = args.wait * 2 + args.seconds + 4 * args.query_timeout + 20.0

    def watchdog():
        print(f"watch.py: error: still running after {budget:.0f} s (a zenoh call hung); giving up",
              file=sys.stderr, flush=True)
        os._exit(2)

    timer = threading.Timer(budget, watchdog)
    timer.daemon = True
    timer.start()

    try:
        session = zenoh.open(make_config(args))
    except Exception as exc:
        print(f"watch.py: error: cannot open a zenoh session connected to {args.endpoint}: {exc}",
              file=sys.stderr)
        return 1

    try:
        # 1. Wait until the expected processes are alive (bounded).
        expected_alive = {f"{prefix}/alive/{name}" for name in args.expect}
        deadline = time.monotonic() + args.wait
        alive = []
        while True:
            alive = list_alive(session, prefix, min(args.query_timeout, 1.0))
            missing = expected_alive - set(alive)
            if not missing or time.monotonic() >= deadline:
                break
            time.sleep(0.1)
        summary["alive_before"] = alive
        summary["waited_s"] = round(time.monotonic() - started, 3)
        missing = sorted(expected_alive - set(alive))
        if missing:
            fail(failures, f"no liveliness token for {', '.join(missing)} within {args.wait} s "
                 f"(listed under {prefix}/alive/**: {alive or 'none'})")

        # 2. Subscribe to everything for the window.
        collector = Collector(prefix)
        subscriber = session.declare_subscriber(f"{prefix}/**", collector)
        window_end = time.monotonic() + args.seconds
        time.sleep(min(args.seconds / 2, 1.0))

        # 3. Ask every info queryable while the subscriber runs (retried until the window
        #    ends if an expected process has not answered yet).
        info_raw = {}
        info_errors = []
        selector = f"{prefix}/**/info"
        while True:
            replies, errors = query_info(session, selector, args.query_timeout)
            info_raw.update(replies)
            info_errors = errors
            answered = {process_of_info_key(prefix, k) for k in info_raw}
            if set(args.expect) <= answered or time.monotonic() >= window_end:
                break
            time.sleep(0.2)
        # A concrete get for anything expected that the wildcard did not find.
        for name in args.expect:
            key = f"{prefix}/{name}/info"
            if key not in info_raw:
                replies, errors = query_info(session, key, args.query_timeout)
                info_raw.update(replies)
                info_errors += errors
        remaining = window_end - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        subscriber.undeclare()

        # 4. Liveliness again, after the window.
        summary["alive"] = list_alive(session, prefix, args.query_timeout)

        keys, status, sub_errors = collector.snapshot()
        for e in sub_errors:
            fail(failures, e)
        summary["keys"] = keys
        summary["samples_total"] = sum(v["count"] for v in keys.values())
        summary["status"] = {}
        for process, s in status.items():
            last = s["last"]
            fields = PLANT_STATUS_FIELDS if process == "plant" else AGENT_STATUS_FIELDS
            summary["status"][process] = {
                "key": s["key"],
                "count": s["count"],
                "encoding": s["encoding"],
                **{f: last.get(f) for f in fields if f in last},
                "first_tick": s["first"].get("tick") if process == "plant" else s["first"].get("sensor_tick"),
                "fields": sorted(last.keys()),
                "last": last,
            }
        summary["info"] = {}
        for key, (encoding, text, json_encoded) in sorted(info_raw.items()):
            process = process_of_info_key(prefix, key) or key
            entry = {"key": key, "encoding": encoding}
            if not json_encoded:
                fail(failures, f"{key}: info reply announced as {encoding!r}, not application/json")
            try:
                data = json.loads(text)
            except ValueError as exc:
                fail(failures, f"{key}: info reply is not valid JSON: {exc}")
            else:
                if isinstance(data, dict):
                    entry.update(summarise_info(process, data))
                else:
                    fail(failures, f"{key}: info reply is JSON but not an object")
            summary["info"][process] = entry
        for e in info_errors:
            fail(failures, e)

        # Short fields a user (or a test) reads first.
        plant = summary["status"].get("plant", {})
        summary["plant_tick"] = plant.get("tick")
        summary["agent_modes"] = {
            p: s.get("status") for p, s in summary["status"].items() if p not in ("plant", "supervisor")
        }

        for name in args.expect:
            if name not in summary["status"]:
                fail(failures, f"no JSON status from {name} on {prefix}/{name}/status in {args.seconds} s "
                     f"(keys seen: {', '.join(keys) or 'none'})")
            if name not in summary["info"]:
                fail(failures, f"no reply from {prefix}/{name}/info (asked {selector} and the concrete key)")
    except Exception as exc:
        fail(failures, f"unexpected {type(exc).__name__}: {exc}")

    summary["elapsed_s"] = round(time.monotonic() - started, 3)
    summary["ok"] = not failures
    summary["failures"] = failures
    print(json.dumps(summary, sort_keys=True), flush=True)

    # Close in the background: closing can hang under packet loss (zenoh #2675).
    closer = threading.Thread(target=session.close, daemon=True)
    closer.start()
    closer.join(5.0)

    for message in failures:
        print(f"watch.py: error: {message}", file=sys.stderr)
    sys.stderr.flush()
    code = 1 if failures else 0
    # Skip interpreter teardown of the native module (bounded exit).
    os._exit(code)


if __name__ == "__main__":
    sys.exit(main())
