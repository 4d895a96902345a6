#!/usr/bin/env python3
"""Copies a session file without some of its channels, with the field's own writer (the `mcap`
package): `strip_session.py IN.mcap OUT.mcap --drop /actuate/ticks`. The tests use it to show
that `x2c-actuate --replay` needs no tick channel to reproduce the ticks; a lab can use it to
hand over a session without, say, its images (`--drop /capture/image --drop /warp/image`)."""

import argparse
import sys

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input")
    ap.add_argument("output")
    ap.add_argument("--drop", action="append", default=[], help="a topic to leave out")
    args = ap.parse_args()
    kept = dropped = 0
    with open(args.input, "rb") as f, open(args.output, "wb") as out:
        reader = make_reader(f)
        w = Writer(out, compression=CompressionType.ZSTD)
        header = reader.get_header()
        w.start(profile=header.profile, library=header.library)
        schema_ids, channel_ids = {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic in args.drop:
                dropped += 1
                continue
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                channel_ids[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding,
                    schema_ids.get(channel.schema_id, 0), channel.metadata)
            w.add_message(channel_ids[channel.id], message.log_time, message.data,
                          message.publish_time, message.sequence)
            kept += 1
        for rec in reader.iter_metadata():
            w.add_metadata(rec.name, dict(rec.metadata))
        w.finish()
    print(f'{{"kept": {kept}, "dropped": {dropped}}}')
    return 0


if __name__ == "__main__":
    sys.exit(main())
