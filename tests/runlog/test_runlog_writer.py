"""RunLogger: every message validates against its channel's schema, round trip,
metadata, events, drop counting, bad input."""

from __future__ import annotations

import io
import json
import math
import os
import threading
import time

import jsonschema
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from runlog_types import Everything, Mode, TruthPole, Vec

import runlog
from runlog import LoggerClosedError, RunlogError, RunLogger, TopicError, foxglove, to_ns
from runlog.mcapfile import _McapWriter
from runlog.message import viewer_problems


@pytest.fixture(params=["thread", "process"])
def writer(request) -> str:
    """Where the file is written: the logging process's thread, or a writer process."""
    return request.param


def _pole(t: float, nan: bool = False) -> TruthPole:
    return TruthPole(
        t=t,
        p=[t, math.nan if nan else 0.0, 1.0],
        v=[0.1, 0.0, 0.0],
        n=[0.0, 0.0, 1.0],
        omega=[0.0, 0.5, 0.0],
        attached=t < 1.0,
    )


DICT_SCHEMA = {
    "type": "object",
    "properties": {"seq": {"type": "integer"}, "roll": {"type": ["number", "null"]}},
    "required": ["seq", "roll"],
    "additionalProperties": False,
}


def test_every_message_validates_against_its_channel_schema(tmp_path, writer) -> None:
    path = tmp_path / "run.mcap"
    with RunLogger(
        path, writer=writer, clock="sim", run={"config": {"vehicle": {"mass": 1.2}}, "seed": 7}
    ) as log:
        log.register("/telemetry/ATTITUDE", "mavlink.ATTITUDE", DICT_SCHEMA)
        for k in range(200):
            t = k * 0.01
            log.write("/truth/pole", _pole(t, nan=k % 7 == 0), to_ns(t))
            log.write(
                "/telemetry/ATTITUDE", {"seq": k, "roll": math.nan if k == 3 else 0.1}, to_ns(t)
            )
            log.write(
                "/tf",
                foxglove.frame_transform(to_ns(t), "vehicle", [t, 0, 1], [1, 0, 0, 0]),
                to_ns(t),
            )
            log.write(
                "/scene",
                foxglove.vehicle_pole_scene(
                    to_ns(t), [t, 0, 1], [1, 0, 0, 0], [t, 0, 1.6], [0.3, 0, 0.95], attached=k < 100
                ),
                to_ns(t),
            )
        log.write(
            "/everything",
            Everything(
                f=math.inf,
                i=1,
                b=False,
                s="s",
                lf=[],
                li=[],
                t3=(1, 2, 3),
                tv=(),
                mixed=(1, "x"),
                opt=None,
                opt_vec=None,
                nested=Vec(1, 2),
                vecs=[],
                lit="attached",
                mode=Mode.ATTACHED,
                d={"k": math.nan},
            ),
            to_ns(2.0),
        )
        log.event("phase throw", to_ns(1.0), level="INFO", name="offboard")
        log.event("abort: tilt", to_ns(1.5), level="ERROR", name="offboard")
    reader = runlog.LogReader(path)
    counts: dict[str, int] = {}
    for rec in reader:
        schema_name, schema = reader.schemas[rec.topic]
        jsonschema.validators.validator_for(schema)(schema).validate(rec.data)
        counts[rec.topic] = counts.get(rec.topic, 0) + 1
    assert reader.complete
    assert counts == {
        "/truth/pole": 200,
        "/telemetry/ATTITUDE": 200,
        "/tf": 200,
        "/scene": 200,
        "/everything": 1,
        "/events": 2,
    }
    assert reader.schemas["/events"][0] == "foxglove.Log"
    for topic, (_, schema) in reader.schemas.items():  # Foxglove can read every channel
        assert viewer_problems(schema) == [], topic
    assert reader.schemas["/telemetry/ATTITUDE"][1]["$ref"] == "#/definitions/exact"
    assert reader.schemas["/tf"][0] == "foxglove.FrameTransform"
    assert reader.schemas["/scene"][0] == "foxglove.SceneUpdate"
    assert reader.schemas["/truth/pole"][0] == "pole_acrobatics.TruthPole"


def test_round_trip_preserves_values_times_and_order(tmp_path, writer) -> None:
    path = tmp_path / "rt.mcap"
    sent = [_pole(k * 0.0025) for k in range(500)]
    with RunLogger(path, writer=writer) as log:
        for m in sent:
            log.write("/truth/pole", m, to_ns(m.t))
    got = list(runlog.read(path))
    assert [t for _, t, _ in got] == [to_ns(m.t) for m in sent]
    assert [TruthPole.from_dict(d) for _, _, d in got] == sent


def test_run_and_clock_metadata(tmp_path, writer) -> None:
    path = tmp_path / "meta.mcap"
    with RunLogger(
        path, writer=writer, clock="unix", run={"config": {"a": [1, 2]}, "seed": 3}
    ) as log:
        log.add_metadata("plan", {"T": 2.5, "format": "pole-throw-plan/1"})
        log.add_metadata("clock", {"jitter": {"p99_ms": 0.2}})  # merges, hides nothing
    run = runlog.read_run(path)
    assert run["config"] == {"a": [1, 2]} and run["seed"] == 3 and run["clock"] == "unix"
    assert run["version"] and "git_commit" in run
    meta = runlog.read_metadata(path)
    assert meta["clock"]["name"] == "unix" and json.loads(meta["clock"]["jitter"])["p99_ms"] == 0.2
    assert runlog.decode_metadata(meta["plan"]) == {"T": 2.5, "format": "pole-throw-plan/1"}
    assert runlog.decode_metadata(meta["runlog_stats"])["dropped"] == 0


def test_event_fields_follow_foxglove_log(tmp_path, writer) -> None:
    path = tmp_path / "ev.mcap"
    with RunLogger(path, writer=writer) as log:
        log.event("armed", 1_500_000_001, level="WARN", name="sitl")
        log.event("landed", 2_000_000_000, level=1, name="sitl", file="x.py", line=9)
    events = [d for _, _, d in runlog.read(path)]
    assert events[0]["timestamp"] == {"sec": 1, "nsec": 500_000_001}
    assert events[0]["level"] == foxglove.LogLevel.WARNING
    assert events[0]["file"].endswith("test_runlog_writer.py") and events[0]["line"] > 0
    assert events[1] == {
        "timestamp": {"sec": 2, "nsec": 0},
        "level": 1,
        "message": "landed",
        "name": "sitl",
        "file": "x.py",
        "line": 9,
    }


class _Blocker:
    """A value whose JSON conversion blocks the writer thread until released."""

    def __init__(self) -> None:
        self.entered = threading.Event()
        self.release = threading.Event()

    def tolist(self) -> list[float]:
        self.entered.set()
        self.release.wait(10.0)
        return [0.0]


def test_full_queue_drops_are_counted_and_reported(tmp_path, writer) -> None:
    path = tmp_path / "drops.mcap"
    blocker = _Blocker()
    log = RunLogger(path, writer=writer, queue_size=2)
    log.register("/x", "test.X", {"type": "object"})
    assert log.write("/x", {"v": blocker}, 0)
    assert blocker.entered.wait(10.0)  # the writer is stuck inside the first message
    results = [log.write("/truth/pole", _pole(k * 0.01), to_ns(k * 0.01)) for k in range(10)]
    assert results == [True, True] + [False] * 8
    assert log.dropped == 8 and log.dropped_by_topic == {"/truth/pole": 8}
    assert log.event("still logged", to_ns(0.5))  # events bypass the full queue
    blocker.release.set()
    log.close()
    assert log.written == 1 + 2 + 1 + 1  # blocked, queued, event, drop warning
    recs = list(runlog.read(path))
    warnings = [d["message"] for topic, _, d in recs if topic == "/events" and d["level"] == 3]
    assert warnings == ["runlog dropped 8 messages (total 8): queue full"]
    assert "still logged" in [d["message"] for topic, _, d in recs if topic == "/events"]
    stats = runlog.decode_metadata(runlog.read_metadata(path)["runlog_stats"])
    assert stats["dropped"] == 8 and stats["dropped_by_topic"] == {"/truth/pole": 8}


def test_bad_use_raises_clear_errors(tmp_path) -> None:
    with pytest.raises(RunlogError, match="clock"):
        RunLogger(tmp_path / "a.mcap", clock="wall")
    (tmp_path / "file").write_text("not a directory")
    with pytest.raises(RunlogError, match="cannot open"):
        RunLogger(tmp_path / "file" / "b.mcap")
    log = RunLogger(tmp_path / "b.mcap")
    with pytest.raises(TopicError, match="not registered"):
        log.write("/raw", {"a": 1}, 0)
    log.write("/truth/pole", _pole(0.0), 0)
    with pytest.raises(TopicError, match="TruthPole"):
        log.write("/truth/pole", Vec(1, 2), 0)
    with pytest.raises(RunlogError, match=">= 0"):
        log.write("/truth/pole", _pole(0.0), -1)
    with pytest.raises(RunlogError, match="to_ns"):
        log.write("/truth/pole", _pole(0.0), 0.5)
    with pytest.raises(RunlogError, match="level"):
        log.event("x", 0, level="LOUD")
    log.close()
    with pytest.raises(LoggerClosedError):
        log.write("/truth/pole", _pole(0.0), 0)
    log.close()  # idempotent


def test_unencodable_value_is_counted_not_fatal(tmp_path, writer) -> None:
    path = tmp_path / "err.mcap"
    with RunLogger(path, writer=writer) as log:
        log.register("/x", "test.X", {"type": "object"})
        log.write("/x", {"v": object()}, 0)
        log.write("/x", {"v": 1}, 1)
    assert log.errors == 1
    assert [d for _, _, d in runlog.read(path)] == [{"v": 1}]


def test_concurrent_writers_lose_nothing(tmp_path, writer) -> None:
    path = tmp_path / "mt.mcap"
    with RunLogger(path, writer=writer) as log:

        def worker(k: int) -> None:
            for i in range(500):
                log.write(f"/w{k}", _pole(i * 0.001), i)

        threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    assert log.dropped == 0
    topics = [topic for topic, _, _ in runlog.read(path)]
    assert sorted(set(topics)) == ["/w0", "/w1", "/w2", "/w3"] and len(topics) == 2000


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 2), st.integers(0, 2**40), st.binary(max_size=300)),
        max_size=80,
    ),
    st.sampled_from([CompressionType.NONE, CompressionType.ZSTD]),
)
def test_fast_message_records_are_the_mcap_librarys_bytes(messages, compression) -> None:
    """_McapWriter.add_message writes exactly what mcap's own Writer.add_message writes:
    records, chunk boundaries (small chunks), message indexes and statistics."""
    files = []
    for cls in (_McapWriter, Writer):
        out = io.BytesIO()
        w = cls(out, chunk_size=512, compression=compression)
        assert cls is Writer or w._fast
        w.start(profile="", library="test")
        sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
        channels = [w.register_channel(f"/c{i}", "json", sid) for i in range(3)]
        for seq, (c, t, data) in enumerate(messages):
            w.add_message(channels[c], t, data, t, seq)
            if seq % 17 == 16:
                w.add_metadata("m", {"k": str(seq)})
        w.finish()
        files.append(out.getvalue())
    assert files[0] == files[1]
    if messages:
        read = [
            (m.log_time, m.data)
            for _, _, m in make_reader(io.BytesIO(files[0])).iter_messages(log_time_order=False)
        ]
        assert read == [(t, data) for _, t, data in messages]


@pytest.mark.skipif(not hasattr(os, "getpriority"), reason="POSIX only")
def test_writer_thread_runs_nicer_than_the_loop_that_logs(tmp_path):
    """The writer yields a contended core to the control loop (Linux: nice per thread)."""
    main_nice = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    log = RunLogger(tmp_path / "nice.mcap")
    try:
        deadline = time.monotonic() + 5.0
        tid = log._thread.native_id
        while os.getpriority(os.PRIO_PROCESS, tid) == main_nice and time.monotonic() < deadline:
            time.sleep(0.01)  # the thread sets it as it starts
        assert os.getpriority(os.PRIO_PROCESS, tid) >= max(main_nice, 10)
        assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_nice
    finally:
        log.close()


def test_write_pending_beside_the_writer_thread_keeps_order_and_loses_nothing(tmp_path, writer):
    """A lockstep loop encodes in its waits (write_pending) while the writer thread
    also drains: every message once, in write order, sequence numbers unbroken."""
    path = tmp_path / "pending.mcap"
    sent = [_pole(k * 0.001) for k in range(3000)]
    by_caller = 0
    with RunLogger(path, writer=writer, flush_interval_s=0.01) as log:
        assert log.write_pending() == 0  # nothing queued
        time.sleep(0.2)  # the writer thread's first job: the run record (a git lookup)
        for k, m in enumerate(sent):
            log.write("/truth/pole", m, to_ns(m.t))
            if k % 3 == 0:
                log.event(f"event {k}", to_ns(m.t))
            if k % 2 == 0:
                by_caller += log.write_pending(limit=3)
    assert by_caller > 0 and log.dropped == 0 and log.errors == 0
    assert log.write_pending() == 0  # closed: nothing, no error
    with open(path, "rb") as f:
        reader = make_reader(f)
        pole_seq = [
            msg.sequence
            for _, channel, msg in reader.iter_messages(log_time_order=False)
            if channel.topic == "/truth/pole"
        ]
    assert pole_seq == list(range(len(sent)))
    got = [TruthPole.from_dict(d) for topic, _, d in runlog.read(path) if topic == "/truth/pole"]
    assert got == sent
    events = [d["message"] for topic, _, d in runlog.read(path) if topic == "/events"]
    assert events == [f"event {k}" for k in range(0, len(sent), 3)]


def test_the_run_record_comes_first_though_the_caller_does_not_wait_for_it(tmp_path, writer):
    """The writer thread looks the git commit up and writes `run` and `clock` first;
    messages written (and write_pending asked) at once come after them."""
    from mcap.records import Message as McapMessage
    from mcap.records import Metadata
    from mcap.stream_reader import StreamReader

    path = tmp_path / "first.mcap"
    with RunLogger(path, writer=writer, run={"seed": 5}) as log:
        for k in range(50):
            log.write("/truth/pole", _pole(k * 0.01), to_ns(k * 0.01))
            log.write_pending(5)
    with open(path, "rb") as f:
        kinds = [
            r.name if isinstance(r, Metadata) else "message"
            for r in StreamReader(f).records
            if isinstance(r, Metadata | McapMessage)
        ]
    assert kinds[:2] == ["run", "clock"] and kinds.count("message") == 50
    run = runlog.read_run(path)
    assert run["seed"] == 5 and "git_commit" in run
