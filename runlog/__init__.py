"""runlog: MCAP logging of typed messages, crash-safe, readable by Foxglove.

Writing::

    from runlog import Message, RunLogger, to_ns
    with RunLogger("run.mcap", clock="sim", run={"config": cfg, "seed": 1}) as log:
        log.write("/truth/pole", TruthPole(...), log_time_ns=to_ns(t))
        log.event("armed", to_ns(t), level="INFO", name="sitl")

Reading (also unfinished files)::

    for topic, log_time_ns, data in runlog.read("run.mcap"):
        ...

Depends on nothing else of ours.
"""

from runlog import foxglove
from runlog.errors import LoggerClosedError, LogReadError, RunlogError, SchemaError, TopicError
from runlog.message import Message, encode_json, sanitize
from runlog.reader import LogReader, Record, decode_metadata, read, read_metadata, read_run
from runlog.writer import EVENTS_TOPIC, RunLogger, log_level, to_ns, unix_ns

__all__ = [
    "EVENTS_TOPIC",
    "LogReadError",
    "LogReader",
    "LoggerClosedError",
    "Message",
    "Record",
    "RunLogger",
    "RunlogError",
    "SchemaError",
    "TopicError",
    "decode_metadata",
    "encode_json",
    "foxglove",
    "log_level",
    "read",
    "read_metadata",
    "read_run",
    "sanitize",
    "to_ns",
    "unix_ns",
]
