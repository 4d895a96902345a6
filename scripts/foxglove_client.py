#!/usr/bin/env python3
"""A Foxglove WebSocket client (`foxglove.websocket.v1`, written from the protocol's spec at
github.com/foxglove/ws-protocol, on the `websockets` package) for `x2c monitor --foxglove`:
connects, reads `serverInfo` and the advertised channels, subscribes to some topics, decodes
their binary message frames (opcode 1: subscription id u32 LE, timestamp u64 LE, payload) and
checks each payload against its channel's JSON Schema; then tries to publish (a client
`advertise`, then a client message frame) and reports the server's answers. Prints one JSON
object. Used by the integration tests (`tests/it/session.rs`).

    foxglove_client.py ws://127.0.0.1:8765 --topic /regress/controls --topic /actuate/ticks --count 100
"""

import argparse
import json
import struct
import sys
import time

import jsonschema
from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.websocket.v1"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("url")
    ap.add_argument("--topic", action="append", default=[])
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--timeout-s", type=float, default=120.0)
    args = ap.parse_args()
    out = {"subprotocol": None, "server_info": None, "channels": {}, "received": {},
           "invalid": {}, "bad_frames": 0, "publish_refusals": [], "timestamps_monotonic": True}
    with connect(args.url, subprotocols=[SUBPROTOCOL], open_timeout=30) as ws:
        out["subprotocol"] = ws.subprotocol
        info = json.loads(ws.recv(timeout=30))
        out["server_info"] = info
        adv = json.loads(ws.recv(timeout=30))
        assert adv["op"] == "advertise", adv
        by_topic = {c["topic"]: c for c in adv["channels"]}
        out["channels"] = {t: c["schemaName"] for t, c in by_topic.items()}
        subs, validators, last_ts = {}, {}, {}
        for i, topic in enumerate(args.topic):
            ch = by_topic[topic]
            subs[i + 1] = topic
            validators[topic] = jsonschema.Draft202012Validator(json.loads(ch["schema"]))
            out["received"][topic] = 0
            out["invalid"][topic] = 0
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sid, "channelId": by_topic[t]["id"]} for sid, t in subs.items()]}))
        deadline = time.monotonic() + args.timeout_s
        while time.monotonic() < deadline and any(n < args.count for n in out["received"].values()):
            msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(msg, str):
                continue
            if len(msg) < 13 or msg[0] != 1:
                out["bad_frames"] += 1
                continue
            sid, ts = struct.unpack_from("<IQ", msg, 1)
            topic = subs.get(sid)
            if topic is None:
                out["bad_frames"] += 1
                continue
            if ts < last_ts.get(topic, 0):
                out["timestamps_monotonic"] = False
            last_ts[topic] = ts
            doc = json.loads(msg[13:])
            if list(validators[topic].iter_errors(doc)):
                out["invalid"][topic] += 1
            out["received"][topic] += 1
        # Client publishing: the server advertised no `clientPublish`; try anyway.
        ws.send(json.dumps({"op": "advertise", "channels": [
            {"id": 1, "topic": "/regress/controls", "encoding": "json", "schemaName": "x2c.ControlVector"}]}))
        ws.send(struct.pack("<BI", 1, 1) + b'{"values": {}}')
        ws.send(json.dumps({"op": "setParameters", "parameters": [{"name": "x", "value": 1}]}))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and len(out["publish_refusals"]) < 3:
            msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "status":
                    out["publish_refusals"].append(m)
    json.dump(out, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
