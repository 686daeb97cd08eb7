"""Write a small MCAP run log with runlog, read it back three ways, print a table.

What it shows:

- a log message type: a ``@dataclass`` subclass of ``runlog.Message`` whose JSON
  schema comes from its type hints (here ``PoleSample``, the pole's centre and
  axis, our frame I, SI units);
- ``runlog.RunLogger`` writing a drop of the pole (the free flight of
  ``planner.flight.predict_flight`` from the seed's release, sampled at
  ``--rate``) to ``/truth/pole``, one ``/events`` entry at the apex, and the
  ``run`` metadata record (config, seed);
- reading it back: ``runlog.read`` (topic, log time, dict per message),
  ``runlog.read_run`` (the ``run`` record) and
  ``flightstack.analysis.load_run`` (numpy arrays per topic and field).

Log times are integer nanoseconds on the clock named in the file ("sim" here,
seconds after the release; ``runlog.to_ns`` converts).

Run::

    python examples/read_log.py --out /tmp/pole.mcap --rows 8
"""

from __future__ import annotations

import argparse
import collections
import sys
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

import runlog
from flightstack.analysis import load_run
from flightstack.errors import FlightstackError
from planner.config import PoleConfig, ThrowConfig, load_spec, resolve_file, to_dict
from planner.flight import predict_flight, release_state


@dataclass
class PoleSample(runlog.Message):
    """The pole's centre p (m), velocity v (m/s) and axis n, our frame I."""

    SCHEMA_NAME: ClassVar[str] = "examples.PoleSample"
    t: float
    p: list[float]
    v: list[float]
    n: list[float]
    airborne: bool


def write_log(path: str, rate_hz: float) -> int:
    """Log the pole's flight from the seed's release; returns the messages written."""
    pole = load_spec(PoleConfig, resolve_file(None, "pole.toml"))
    throw = load_spec(ThrowConfig, resolve_file(None, "throw.toml"))
    x, z, vx, vz, _theta, alpha, alpha_dot = throw.s_T
    flight = predict_flight(
        release_state(x, z, vx, vz, alpha, alpha_dot, pole.L), pole, ground=-2.0
    )
    step = max(1, round(1.0 / (rate_hz * (flight.t[1] - flight.t[0]))))
    count = 0
    with runlog.RunLogger(
        path, clock="sim", run={"config": {"pole": to_dict(pole)}, "seed": 0}
    ) as log:
        for t, s in zip(flight.t[::step], flight.states[::step], strict=True):
            sample = PoleSample(float(t), list(s[0:3]), list(s[3:6]), list(s[6:9]), True)
            log.write("/truth/pole", sample, log_time_ns=runlog.to_ns(t))
            count += 1
        log.event("apex", runlog.to_ns(flight.apex_time), level="INFO", name="example")
    return count


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="pole.mcap", help="MCAP file to write (pole.mcap)")
    parser.add_argument("--rate", type=float, default=50.0, help="samples per second (50)")
    parser.add_argument("--rows", type=int, default=10, help="table rows to print (10)")
    args = parser.parse_args(argv)
    if not 0 < args.rate <= 100:
        parser.error(f"--rate {args.rate} must be in (0, 100] (the prediction's step is 10 ms)")

    try:
        written = write_log(args.out, args.rate)
        per_topic = collections.Counter(topic for topic, _t, _msg in runlog.read(args.out))
        run_record = runlog.read_run(args.out)
        run = load_run(args.out)
    except (runlog.RunlogError, FlightstackError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1

    print(f"wrote {args.out}: {written} samples, clock {run.clock!r}, complete {run.complete}")
    print(
        "messages per topic (runlog.read): "
        + ", ".join(f"{k} {v}" for k, v in sorted(per_topic.items()))
    )
    print(
        f"run record (runlog.read_run): seed {run_record['seed']}, "
        f"L = {run_record['config']['pole']['L']} m"
    )
    for e in run.events:
        print(f"event at {e['t']:.3f} s: {e['message']} ({e['name']})")
    pole = run.topics["/truth/pole"]
    p, v, n = pole["p"], pole["v"], pole["n"]
    print(f"/truth/pole (load_run): {pole.n} messages, fields {', '.join(sorted(pole))}")
    print(f"{'t s':>7s} {'x m':>7s} {'z m':>7s} {'vx m/s':>7s} {'vz m/s':>7s} {'tilt rad':>8s}")
    for i in np.linspace(0, pole.n - 1, min(args.rows, pole.n)).round().astype(int):
        tilt = float(np.arccos(np.clip(n[i, 2], -1.0, 1.0)))
        row = (pole.t[i], p[i, 0], p[i, 2], v[i, 0], v[i, 2])
        print(" ".join(f"{x:7.3f}" for x in row) + f" {tilt:8.3f}")
    k = int(np.argmax(p[:, 2]))
    print(f"highest sample: z = {p[k, 2]:.3f} m at {pole.t[k]:.3f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
