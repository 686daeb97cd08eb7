"""``python -m runlog FILE.mcap [--topic T ...] [--json]``: look into a log.

Without ``--topic``: whether the file is complete, its clock, the `run` record's
main keys, and per topic the schema, message count and time span. With
``--topic``: the messages of those topics as JSON lines
(``{"topic", "log_time_ns", "data"}``), for ``jq`` and friends. Works on
unfinished files.
"""

from __future__ import annotations

import argparse
import json
import sys

from runlog.errors import RunlogError
from runlog.reader import LogReader, decode_metadata


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m runlog", description=__doc__.splitlines()[0])
    parser.add_argument("path", help="an MCAP file written by runlog (finished or not)")
    parser.add_argument("--topic", action="append", help="print this topic's messages (repeat)")
    parser.add_argument("--json", action="store_true", help="summary as JSON")
    args = parser.parse_args(argv)
    try:
        reader = LogReader(args.path)
        if args.topic:
            for rec in reader.records(args.topic):
                line = {"topic": rec.topic, "log_time_ns": rec.log_time_ns, "data": rec.data}
                print(json.dumps(line))
            return 0
        topics: dict[str, dict] = {}
        for rec in reader:
            entry = topics.setdefault(
                rec.topic, {"schema": rec.schema_name, "count": 0, "first_s": None, "last_s": None}
            )
            entry["count"] += 1
            t = rec.log_time_ns * 1e-9
            entry["first_s"] = t if entry["first_s"] is None else min(entry["first_s"], t)
            entry["last_s"] = t if entry["last_s"] is None else max(entry["last_s"], t)
    except RunlogError as exc:
        print(f"runlog: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. piped into head
        return 0
    run = decode_metadata(reader.metadata.get("run", {}))
    summary = {
        "path": args.path,
        "complete": reader.complete,
        "clock": reader.metadata.get("clock", {}).get("name") or run.get("clock"),
        "run": {k: run.get(k) for k in ("version", "git_commit", "seed", "argv") if k in run},
        "metadata": sorted(reader.metadata),
        "topics": topics,
        "malformed": reader.malformed,
    }
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    state = "complete" if reader.complete else "UNFINISHED (no footer; read up to the last chunk)"
    print(f"{args.path}: {state}, clock {summary['clock']}")
    for k, v in summary["run"].items():
        print(f"  {k}: {v}")
    print(f"  metadata records: {', '.join(summary['metadata'])}")
    width = max((len(t) for t in topics), default=5)
    for topic, e in sorted(topics.items()):
        print(
            f"  {topic:<{width}}  {e['count']:>8}  {e['first_s']:12.3f} .. {e['last_s']:12.3f} s"
            f"  {e['schema']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
