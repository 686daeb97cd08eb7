"""Load an MCAP run log into numpy arrays, one per topic and field.

``load_run("run.mcap").topics["/truth/pole"]["p"]`` is an (N, 3) array,
``...["attached"]`` an (N,) bool array, ``.t`` the log times in seconds. Nested
objects are flattened with dots (``"timestamp.sec"``), fixed-length number lists
become 2-D arrays, ``null`` becomes NaN, strings and ragged lists become object
arrays. Unfinished files (writer killed) load up to their last complete chunk;
``RunData.complete`` tells. Works the same in scripts and notebooks.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np

import runlog
from flightstack.errors import FlightstackError

_log = logging.getLogger(__name__)


class TopicData(Mapping[str, np.ndarray]):
    """The messages of one topic as arrays: ``data[field]``, ``data.t`` (log time, s).

    ``data["t"]`` is the message's own ``t`` field when it has one, else the log
    time; ``data["log_time"]`` is always the log time in seconds.
    """

    def __init__(
        self, topic: str, schema_name: str, log_time_ns: np.ndarray, columns: dict[str, np.ndarray]
    ) -> None:
        self.topic = topic
        self.schema_name = schema_name
        self.log_time_ns = log_time_ns
        self.t = log_time_ns.astype(float) * 1e-9
        self._columns = dict(columns)
        self._columns["log_time"] = self.t
        self._columns.setdefault("t", self.t)

    def __getitem__(self, key: str) -> np.ndarray:
        try:
            return self._columns[key]
        except KeyError:
            raise KeyError(
                f"{self.topic} has no field {key!r}; fields: {sorted(self._columns)}"
            ) from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._columns)

    def __len__(self) -> int:
        return len(self._columns)

    @property
    def n(self) -> int:
        """Number of messages."""
        return len(self.t)

    def __repr__(self) -> str:
        return f"TopicData({self.topic!r}, n={self.n}, fields={sorted(self._columns)})"

    def interp(self, key: str, t: np.ndarray | float) -> np.ndarray:
        """Field ``key`` linearly interpolated at times ``t`` (s, log clock), per column."""
        values = np.asarray(self[key], dtype=float)
        tq = np.atleast_1d(np.asarray(t, dtype=float))
        if values.ndim == 1:
            out = np.interp(tq, self.t, values)
        else:
            out = np.stack([np.interp(tq, self.t, values[:, i]) for i in range(values.shape[1])], 1)
        return out if np.ndim(t) else out[0]

    def between(self, t0: float, t1: float) -> np.ndarray:
        """Boolean mask of messages with t0 <= log time < t1."""
        return (self.t >= t0) & (self.t < t1)


@dataclass
class RunData:
    """A loaded log: ``topics[topic][field]``, metadata, the decoded `run` record."""

    path: Path
    topics: dict[str, TopicData]
    metadata: dict[str, dict[str, str]]
    run: dict[str, Any]
    clock: str
    complete: bool
    malformed: int = 0
    events: list[dict[str, Any]] = field(default_factory=list)

    def __contains__(self, topic: str) -> bool:
        return topic in self.topics

    def get(self, topic: str) -> TopicData | None:
        return self.topics.get(topic)

    def matching(self, prefix: str) -> dict[str, TopicData]:
        """Topics starting with ``prefix`` (e.g. "/telemetry/", "/mocap/")."""
        return {k: v for k, v in self.topics.items() if k.startswith(prefix)}


def config_value(run: RunData, *path: str, default: Any = None) -> Any:
    """A value of the run record's resolved config, e.g. ("experiment", "estimator", ...)."""
    node: Any = run.run.get("config", {})
    for key in path:
        if not isinstance(node, dict) or key not in node:
            return default
        node = node[key]
    return node


def _flatten(data: Any, prefix: str, out: dict[str, Any]) -> None:
    if isinstance(data, dict):
        for k, v in data.items():
            _flatten(v, f"{prefix}{k}.", out)
        return
    out[prefix[:-1]] = data


def _column_general(values: list[Any]) -> np.ndarray:
    """The best array for one field's values across messages (any mix of types)."""
    sample = next((v for v in values if v is not None), None)
    if sample is None:  # e.g. an optional float that was never set
        return np.full(len(values), np.nan)
    if isinstance(sample, bool):
        if all(isinstance(v, bool) for v in values):
            return np.array(values, dtype=bool)
        return np.array(values, dtype=object)
    if isinstance(sample, int | float):
        if all(isinstance(v, int | float) or v is None for v in values):
            return np.array([np.nan if v is None else v for v in values], dtype=float)
    if isinstance(sample, list):
        lengths = {len(v) for v in values if isinstance(v, list)}
        if len(lengths) == 1 and all(isinstance(v, list) for v in values):
            flat = [x for v in values for x in v]
            if all(
                isinstance(x, int | float) and not isinstance(x, bool) or x is None for x in flat
            ):
                arr = np.array([np.nan if x is None else x for x in flat], dtype=float)
                return arr.reshape(len(values), lengths.pop())
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


_NONE = type(None)
_NUMBERS = {int, float, _NONE}


def _column(values: list[Any]) -> np.ndarray:
    """:func:`_column_general`'s array, with the common cases decided by the set of
    exact types (JSON gives exact ones) instead of per-value isinstance checks."""
    types = set(map(type, values))
    if types <= _NUMBERS:  # (bool is not int here: a bool column is bool, a mix object)
        if types != {_NONE}:
            return np.array(values, dtype=float)  # numpy turns None into NaN
    elif types == {bool}:
        return np.array(values, dtype=bool)
    elif types == {list}:
        same_length = len(set(map(len, values))) == 1
        if same_length and set(map(type, chain.from_iterable(values))) <= _NUMBERS:
            return np.array(values, dtype=float).reshape(len(values), len(values[0]))
    return _column_general(values)


def _uniform_columns(rows: list[dict[str, Any]], prefix: str, out: dict[str, np.ndarray]) -> bool:
    """Flatten column by column when every row has the same keys in the same order and
    each field is a dict in all rows or in none: then every row flattens to the same
    key sequence, the one this builds. False (``out`` partly filled) otherwise."""
    keys = list(rows[0])
    if any(list(r) != keys for r in rows):
        return False
    for k in keys:
        values = [r[k] for r in rows]
        kinds = set(map(type, values))
        if dict in kinds:
            if kinds != {dict} or not _uniform_columns(values, f"{prefix}{k}.", out):
                return False
        else:
            out[prefix + k] = _column(values)
    return True


def _columns(rows: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    if rows and all(type(r) is dict for r in rows):
        out: dict[str, np.ndarray] = {}
        if _uniform_columns(rows, "", out):
            return out
    flat_rows = []
    keys: dict[str, None] = {}
    for row in rows:
        flat: dict[str, Any] = {}
        _flatten(row, "", flat)
        flat_rows.append(flat)
        keys.update(dict.fromkeys(flat))
    return {k: _column([r.get(k) for r in flat_rows]) for k in keys}


def load_run(path: str | os.PathLike[str], topics: Iterable[str] | None = None) -> RunData:
    """Load a log file (finished or not) into arrays; ``topics`` limits what is decoded."""
    path = Path(path)
    try:
        reader = runlog.LogReader(path)
        by_topic: dict[str, tuple[list[int], list[dict[str, Any]], str]] = {}
        for rec in reader.records(topics):
            entry = by_topic.get(rec.topic)
            if entry is None:
                entry = by_topic[rec.topic] = ([], [], rec.schema_name)
            entry[0].append(rec.log_time_ns)
            entry[1].append(rec.data)
    except runlog.LogReadError as exc:
        raise FlightstackError(str(exc)) from exc
    data: dict[str, TopicData] = {}
    for topic, (times, rows, schema_name) in by_topic.items():
        t = np.array(times, dtype=np.int64)
        order = np.argsort(t, kind="stable")
        rows_sorted = [rows[i] for i in order]
        data[topic] = TopicData(topic, schema_name, t[order], _columns(rows_sorted))
    run = runlog.decode_metadata(reader.metadata.get("run", {}))
    clock = reader.metadata.get("clock", {}).get("name") or str(run.get("clock", "unknown"))
    events = []
    ev = data.get(runlog.EVENTS_TOPIC)
    if ev is not None:
        for i in range(ev.n):
            events.append(
                {
                    "t": float(ev.t[i]),
                    "level": int(ev["level"][i]) if np.isfinite(ev["level"][i]) else 0,
                    "name": str(ev["name"][i]),
                    "message": str(ev["message"][i]),
                }
            )
    if not reader.complete:
        _log.info("%s is unfinished (no footer); loaded what was written", path)
    return RunData(
        path=path,
        topics=data,
        metadata=reader.metadata,
        run=run,
        clock=clock,
        complete=reader.complete,
        malformed=reader.malformed,
        events=events,
    )
