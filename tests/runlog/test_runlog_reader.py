"""Reading unfinished files: truncated at any byte, and after SIGKILL of a real writer."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st
from logging_child import kill_a_logging_child
from runlog_types import TruthPole

import runlog
from runlog import LogReadError, RunLogger, to_ns
from runlog.reader import _loads


def _write_log(path: Path, n: int, chunk_size: int) -> list[int]:
    times = [to_ns(k * 0.01) for k in range(n)]
    with RunLogger(path, run={"seed": 1}, chunk_size=chunk_size) as log:
        for k, t in enumerate(times):
            log.write("/truth/pole", TruthPole(t * 1e-9, [0.0, 1.0, 2.0], [], [], [], True), t)
            if k % 50 == 0:
                log.event(f"tick {t}", t)
    return times


@pytest.mark.parametrize("chunk_size", [512, 1 << 20])
def test_truncated_anywhere_reads_a_prefix(tmp_path: Path, chunk_size: int) -> None:
    full = tmp_path / "full.mcap"
    times = _write_log(full, 300, chunk_size)
    data = full.read_bytes()
    expected = [(topic, t) for topic, t, _ in runlog.read(full)]
    assert len(expected) == len(times) + 6
    cut_path = tmp_path / "cut.mcap"
    seen_lengths = set()
    seed_at = data.index(b"seed")  # the run record follows the header
    run_end = data.index(b"clock", seed_at)  # ... and the clock record follows it
    for cut in range(1, len(data), max(1, len(data) // 400)):
        cut_path.write_bytes(data[:cut])
        reader = runlog.LogReader(cut_path)
        try:
            got = [(r.topic, r.log_time_ns) for r in reader]
        except LogReadError:  # only a torn header: the writer died inside its constructor
            assert cut < seed_at
            continue
        assert got == expected[: len(got)], f"cut at {cut} is not a prefix"
        assert reader.complete is (cut >= len(data) - 8)  # footer read, only magic cut
        if cut > run_end:
            assert "run" in reader.metadata  # written first, survives any later cut
        seen_lengths.add(len(got))
    if chunk_size < len(data) // 4:  # small chunks: partial files keep partial data
        assert len(seen_lengths) > 3


def test_not_mcap_or_empty_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "text.mcap").write_text("hello world, not an mcap file")
    with pytest.raises(LogReadError, match="empty"):
        list(runlog.read(tmp_path / "empty.mcap"))
    with pytest.raises(LogReadError, match="not an MCAP"):
        list(runlog.read(tmp_path / "text.mcap"))
    with pytest.raises(LogReadError, match="no such"):
        list(runlog.read(tmp_path / "missing.mcap"))


def test_sigkill_keeps_everything_older_than_one_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    progress, _ = kill_a_logging_child(tmp_path, path, run_s=2.5)
    # The last progress line was printed just before the kill; everything written
    # by one second before it must be on disk.
    last_elapsed = progress[-1][1]
    old_enough = [k for k, e in progress if e <= last_elapsed - 1.0]
    assert old_enough, "the child made no progress"
    reader = runlog.LogReader(path)
    seqs = [r.log_time_ns for r in reader]
    assert not reader.complete
    assert reader.metadata["run"]["seed"] == "1"
    assert seqs == list(range(len(seqs)))  # an unbroken prefix
    assert seqs[-1] >= old_enough[-1]


# The reader decodes with orjson where it gives json.loads's objects. Equality here is
# strict: same types (1 is not 1.0), same key order, NaN equals NaN, -0.0 is not 0.0.
def _same(a: object, b: object) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return (math.isnan(a) and math.isnan(b)) or (
            a == b and math.copysign(1, a) == math.copysign(1, b)
        )  # type: ignore[arg-type]
    if isinstance(a, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)  # type: ignore[index]
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))  # type: ignore[arg-type]
    return a == b


def _decode_both(data: bytes) -> tuple[object, object]:
    """(json.loads result or its ValueError's type, the same for the reader's decode)."""
    out = []
    for fn in (json.loads, _loads):
        try:
            out.append(fn(data))
        except ValueError:
            out.append(ValueError)
    return out[0], out[1]


TRICKY = [
    b'{"a": NaN, "b": Infinity, "c": -Infinity}',  # json.loads reads these, orjson refuses
    b'{"a": null, "b": [null, 1.5, null]}',  # what runlog writes for NaN
    b'{"a": 1e400, "b": -1e400}',  # inf in json.loads
    b'{"a": 9223372036854775807, "b": -9223372036854775808, "c": 18446744073709551615}',
    b'{"a": 9223372036854775808, "b": -9223372036854775809, "c": 18446744073709551616}',
    b'{"a": [123456789012345678901234567890, -1000000000000000000000]}',  # orjson: floats
    b"123456789012345678901234567890",
    b'{"a": 1234567890123456789.5, "b": 1.2345678901234567890123e-5}',
    b'{"a": 0.000044493678238417166, "b": 5e-324, "c": 2.4703282292062328e-324}',
    b'{"a": -0, "b": -0.0, "c": 0e0, "d": 1E2}',
    b'{"a": 0.1000000000000000055511151231257827, "b": 2e308, "c": 1e-400}',
    b'{"a": 1e1234567890123456789, "b": 1e-1234567890123456789, "c": 1e0000000000000000000001}',
    b'{"a": "\\ud800", "b": "\\udfff\\ud800"}',  # lone surrogates
    b'{"a": "\\u00e9\\ud83d\\ude00", "b": "\xc3\xa9"}',
    b'{"a": "1234567890123456789012"}',
    b'\xef\xbb\xbf{"a": 1}',  # BOM
    '{"a": 1}'.encode("utf-16"),
    '{"a": 1}'.encode("utf-32-le"),
    b'{"a": 1, "a": 2, "b": 3}',  # duplicate keys: the last value, the first position
    b' \n\t{"a" : [ 1 , 2 ] }\r\n',
    b'{"a": 1} x',
    b'{"a": "\x01"}',
    b'{"a": \xff}',
    b'{"a":',
    b"",
    b"nul",
]


@pytest.mark.parametrize("data", TRICKY)
def test_decode_equals_json_loads_on_tricky_payloads(data: bytes) -> None:
    expected, got = _decode_both(data)
    assert _same(expected, got), (expected, got)


_JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats()
    | st.floats(min_value=-1e-3, max_value=1e-3)
    | st.text(),
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=5), inner, max_size=5)
    ),
    max_leaves=20,
)


@given(_JSON_VALUES, st.sampled_from([None, 1]))
def test_decode_equals_json_loads_on_any_json(value: object, indent: int | None) -> None:
    data = json.dumps(value, indent=indent, ensure_ascii=False).encode("utf-8", "surrogatepass")
    expected, got = _decode_both(data)
    assert expected is not ValueError
    assert _same(expected, got), (data, expected, got)


@given(
    st.from_regex(r"-?(0|[1-9][0-9]{0,30})(\.[0-9]{1,40})?([eE][-+]?[0-9]{1,25})?", fullmatch=True)
)
def test_decode_equals_json_loads_on_any_number_literal(literal: str) -> None:
    """Long mantissas and exponents beyond float range: the same float as float(text)."""
    expected, got = _decode_both(f'{{"x": [{literal}, 1]}}'.encode())
    assert expected is not ValueError
    assert _same(expected, got), (literal, expected, got)


@given(
    st.binary(max_size=40)
    | st.text(alphabet='{}[]":,.-+eE0123456789 nulaNIfity\\', max_size=40).map(str.encode)
)
def test_decode_equals_json_loads_on_any_bytes(data: bytes) -> None:
    expected, got = _decode_both(data)
    assert _same(expected, got), (data, expected, got)


def test_reader_decodes_a_raw_mcap_like_json_loads(tmp_path: Path) -> None:
    """Messages not written by RunLogger (NaN, big integers) read as json.loads reads them."""
    from mcap.writer import Writer

    path = tmp_path / "raw.mcap"
    payloads = [p for p in TRICKY if not isinstance(_decode_both(p)[0], type)]
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("x", "jsonschema", b"{}")
        channel = w.register_channel("/x", "json", schema)
        for i, p in enumerate(payloads + [b"{not json"]):
            w.add_message(channel, log_time=i, data=p, publish_time=i)
        w.finish()
    reader = runlog.LogReader(path)
    got = [r.data for r in reader]
    assert reader.malformed == 1 and reader.complete
    assert len(got) == len(payloads)
    for p, data in zip(payloads, got, strict=True):
        assert _same(json.loads(p), data), p
