#!/usr/bin/env python3
"""Reads an x2c session file with the field's own reader (the `mcap` package), independently of
x2c's Rust reader, and prints one JSON object saying what it holds:

- whether the file has its summary, and the summary's per-channel message counts;
- per channel: schema name and encoding, messages read, whether log times never go back,
  how many messages do not validate against the channel's own JSON Schema (from the file);
- per image channel: messages whose base64 pixels are not `step * height` bytes, and the
  frame ids (stream, seq) it holds;
- the ticks: how many, whether each actuator's tick numbers run without a gap, and the tick
  count of the last actuator telemetry in the file with how many ticks below it the file has
  (all of them, if the recorder lost none);
- the file's metadata records.

Used by the integration tests (`tests/it/session.rs`); also a lab's quick check of a file:
`.x2c/venv/bin/python scripts/check_session.py session.mcap`.
"""

import argparse
import base64
import hashlib
import json
import sys

import jsonschema
from mcap.reader import make_reader


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("file")
    ap.add_argument("--ticks-out", metavar="FILE",
                    help="also write each tick as a JSON line {tick, pid, command} into FILE")
    ap.add_argument("--validate-images", action="store_true",
                    help="validate image messages against their schema too (slow: big strings)")
    args = ap.parse_args()

    ticks_out = open(args.ticks_out, "w") if args.ticks_out else None
    with open(args.file, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        out = {
            "summary": summary is not None,
            "summary_counts": {},
            "channels": {},
            "images": {},
            "ticks": {},
            "metadata": {},
        }
        if summary is not None and summary.statistics is not None:
            for cid, n in summary.statistics.channel_message_counts.items():
                out["summary_counts"][summary.channels[cid].topic] = n
        validators = {}
        last_log = {}
        tick_runs = {}
        last_act_ticks = None
        ticks = []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            ch = out["channels"].setdefault(topic, {
                "schema": schema.name if schema else None,
                "schema_encoding": schema.encoding if schema else None,
                "message_encoding": channel.message_encoding,
                "messages": 0, "monotonic": True, "invalid": 0, "first_invalid": None,
            })
            ch["messages"] += 1
            if topic in last_log and message.log_time < last_log[topic]:
                ch["monotonic"] = False
            last_log[topic] = message.log_time
            doc = json.loads(message.data)
            is_image = schema is not None and schema.name == "foxglove.RawImage"
            if schema is not None and (not is_image or args.validate_images):
                v = validators.get(schema.id)
                if v is None:
                    v = jsonschema.Draft202012Validator(json.loads(schema.data))
                    validators[schema.id] = v
                errors = list(v.iter_errors(doc))
                if errors:
                    ch["invalid"] += 1
                    if ch["first_invalid"] is None:
                        ch["first_invalid"] = errors[0].message[:200]
            if is_image:
                img = out["images"].setdefault(topic, {"bad_size": 0, "ids": [], "sha256": {}})
                px = base64.b64decode(doc["data"])
                if len(px) != doc["step"] * doc["height"]:
                    img["bad_size"] += 1
                img["ids"].append([doc["stream_id"], doc["seq"]])
                rows = b"".join(px[r * doc["step"]: r * doc["step"] + 3 * doc["width"]]
                                for r in range(doc["height"]))
                img["sha256"][f'{doc["stream_id"]}:{doc["seq"]}'] = hashlib.sha256(rows).hexdigest()
            if topic == "/regress/controls":
                out.setdefault("control_ids", []).append([doc["stream_id"], doc["seq"]])
            if topic == "/actuate/ticks":
                if ticks_out is not None:
                    ticks_out.write(json.dumps({"tick": doc["tick"], "pid": doc["pid"],
                                                "command": doc["command"]}) + "\n")
                ticks.append((doc["pid"], doc["tick"]))
                prev = tick_runs.get(doc["pid"])
                if prev is not None and doc["tick"] != prev + 1:
                    out["ticks"].setdefault("gaps", 0)
                    out["ticks"]["gaps"] += 1
                tick_runs[doc["pid"]] = doc["tick"]
            if topic == "/actuate/link":
                last_act_ticks = (doc["pid"], doc["ticks"])
        out["ticks"]["count"] = len(ticks)
        out["ticks"].setdefault("gaps", 0)
        if last_act_ticks is not None:
            pid, n = last_act_ticks
            out["ticks"]["last_telemetry_ticks"] = n
            out["ticks"]["in_file_below_it"] = len({t for p, t in ticks if p == pid and t < n})
        for rec in reader.iter_metadata():
            out["metadata"][rec.name] = dict(rec.metadata)
    if ticks_out is not None:
        ticks_out.close()
    json.dump(out, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
