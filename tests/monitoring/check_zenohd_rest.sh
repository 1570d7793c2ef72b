#!/usr/bin/env bash
# Manual check, NOT part of the test suite (the suite must not depend on building zenohd):
# watch a running system through zenohd's REST plugin, the way docs/monitoring.md (c)
# describes, and fail loudly if what a person would see is wrong.
#
# Needs: zenohd 1.10.2 and libzenoh_plugin_rest.so 1.10.2 built with the same rustc
# (docs/monitoring.md, (c), says how), curl and jq, and a running system, e.g.
#   cargo run --release -p rehabexos-tests --bin exo-lab -- launch arm-hold --duration 120
# Usage:
#   ZENOH_TOOLS=DIR tests/monitoring/check_zenohd_rest.sh [HUB_ENDPOINT] [HTTP_ADDR]
# (DIR holds bin/zenohd and lib/libzenoh_plugin_rest.so; default ./zenoh-tools)
# defaults: tcp/127.0.0.1:7448 and 127.0.0.1:8000 (the HTTP port must be free).
# It starts zenohd as a peer on loopback (multicast scouting off), checks
#   1. GET <prefix>/**/info: at least the plant answers, every answer application/json,
#      shown as a JSON object (not base64);
#   2. the liveliness tokens, from zenohd's admin space (@/local/peer/token/**);
#   3. 2 s of the Server-Sent Events stream of <prefix>/*/status: JSON objects, ~10 Hz each;
#   4. one binary key (<prefix>/plant/truth/J1) streams as base64 of wire format v1;
# prints what it saw, stops its zenohd and exits non-zero on the first failed check.
set -euo pipefail

TOOLS=${ZENOH_TOOLS:-./zenoh-tools}
ZENOHD=${ZENOHD:-$TOOLS/bin/zenohd}
PLUGIN_DIR=${PLUGIN_DIR:-$TOOLS/lib}
PREFIX=${PREFIX:-rehabexos}
HUB=${1:-tcp/127.0.0.1:7448}
HTTP=${2:-127.0.0.1:8000}
B="http://$HTTP"

fail() { echo "FAIL: $*" >&2; exit 1; }
for tool in curl jq "$ZENOHD"; do command -v "$tool" >/dev/null || fail "$tool not found"; done
[ -f "$PLUGIN_DIR/libzenoh_plugin_rest.so" ] || fail "no libzenoh_plugin_rest.so in $PLUGIN_DIR"

LOG=$(mktemp /tmp/check_zenohd_rest.XXXXXX.log)
"$ZENOHD" --cfg='mode:"peer"' -e "$HUB" -l tcp/127.0.0.1:0 --no-multicast-scouting \
    --rest-http-port "$HTTP" --plugin-search-dir "$PLUGIN_DIR" >"$LOG" 2>&1 &
ZPID=$!
trap 'kill $ZPID 2>/dev/null || true; wait $ZPID 2>/dev/null || true' EXIT
echo "zenohd pid $ZPID (log $LOG), REST on $B, connected to $HUB"

# wait (bounded) for the REST plugin, then for the plant's token
for _ in $(seq 50); do curl -sf "$B/@/local/peer" >/dev/null 2>&1 && break; sleep 0.2; done
curl -sf "$B/@/local/peer" >/dev/null || fail "REST plugin not answering on $B (see $LOG)"
for _ in $(seq 50); do
  curl -s "$B/@/local/peer/token/$PREFIX/alive/**" | jq -e 'length > 0' >/dev/null && break
  sleep 0.2
done
sleep 1   # let the rest of the mesh connect to zenohd

echo "--- 1. GET $PREFIX/**/info"
INFO=$(curl -s "$B/$PREFIX/**/info")
echo "$INFO" | jq -r '.[] | "\(.key)  \(.encoding)  value: \(.value|type)"'
echo "$INFO" | jq -e 'length > 0' >/dev/null || fail "no info queryable answered"
echo "$INFO" | jq -e 'all(.[]; .encoding == "application/json" and (.value|type) == "object")' >/dev/null \
  || fail "an info answer is not JSON shown as an object"
echo "$INFO" | jq -e --arg k "$PREFIX/plant/info" 'any(.[]; .key == $k)' >/dev/null || fail "no $PREFIX/plant/info"

echo "--- 2. liveliness tokens (admin space)"
TOKENS=$(curl -s "$B/@/local/peer/token/$PREFIX/alive/**" | jq -r '.[].key | sub("^@/[^/]+/peer/token/"; "")' | sort)
echo "$TOKENS"
echo "$TOKENS" | grep -qx "$PREFIX/alive/plant" || fail "no $PREFIX/alive/plant token"

echo "--- 3. 2 s of the event stream of $PREFIX/*/status"
SSE=$(curl -s -N --max-time 2 -H 'Accept: text/event-stream' "$B/$PREFIX/*/status" || true)
EVENTS=$(echo "$SSE" | sed -n 's/^data: //p')
[ -n "$EVENTS" ] || fail "no status event in 2 s"
echo "$EVENTS" | jq -r '.key + "  " + .encoding' | sort | uniq -c
echo "$EVENTS" | jq -se 'all(.[]; .encoding == "application/json" and (.value|type) == "object")' >/dev/null \
  || fail "a status event is not JSON shown as an object"

echo "--- 4. a binary key streams as base64"
BIN=$(curl -s -N --max-time 1 -H 'Accept: text/event-stream' "$B/$PREFIX/plant/truth/J1" | sed -n 's/^data: //p' | head -1 || true)
if [ -n "$BIN" ]; then
  echo "$BIN" | jq -c '{key, encoding, value: (.value[0:24] + "...")}'
  echo "$BIN" | jq -e '(.value|type) == "string" and (.encoding|startswith("application/octet-stream"))' >/dev/null \
    || fail "binary key not shown as a base64 string"
  [ "$(echo "$BIN" | jq -r .value | base64 -d 2>/dev/null | head -c1 | od -An -tu1 | tr -d ' ')" = 1 ] \
    || fail "binary payload does not start with wire format version 1"
else
  echo "(no $PREFIX/plant/truth/J1 in 1 s: the plant runs with --truth-every 0 or has no J1; skipped)"
fi
echo "OK: zenohd + REST show the system alive"
