#!/usr/bin/env python3
"""Prints a Sparkplug host transcript (tests/sparkplug/host.py --out FILE) as a person reads it:
one line per message (direction, type, device, seq, bdSeq, metrics with `(H)` for
historical ones), the host's connection events, and the errors and notes it found.

    python3 tests/sparkplug/print-transcript.py target/tmp/sparkplug_edge/sparkplug-transcript.jsonl
"""

import json
import sys


def short(value):
    if isinstance(value, float):
        return round(value, 3)
    if isinstance(value, str) and len(value) > 60:
        return value[:60] + "..."
    return value


def main() -> int:
    for line in open(sys.argv[1]):
        record = json.loads(line)
        if "summary" in record:
            print("summary:", json.dumps(record["summary"]))
            continue
        if "type" not in record:
            print(f"   -- host {record.get('event')}")
            continue
        metrics = " ".join(
            f"{m['name']}={short(m['value'])}{'(H)' if m.get('is_historical') else ''}"
            for m in record.get("metrics", [])
        )
        head = f"{record['dir']:3} {record['type']:7} {record.get('device') or '':10}"
        seq = "" if record.get("seq") is None else f"seq {record['seq']:3} "
        bd = "" if record.get("bdseq") is None else f"bdSeq {record['bdseq']} "
        print(f"{head} {seq}{bd}{metrics}")
        for e in record.get("errors", []):
            print(f"      ERROR {e}")
        for n in record.get("notes", []):
            print(f"      note {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
