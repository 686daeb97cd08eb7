"""Motion-capture measurement model: what an OptiTrack system reports of the truth.

At ``rate_hz`` in sim time the model takes the true rigid-body poses and makes one
frame of them: Gaussian position noise, a small random rotation (a rotation
vector with Gaussian components, applied in the body frame), now and then an
outlier (a position jump of ``outlier_size`` in a random direction, as a
mislabelled marker gives), and frames dropped at random. Each frame is queued
for delivery at capture time + ``latency`` (sim time); :mod:`sitl.natnet_server`
puts due frames on the wire. All randomness comes from one seeded generator, so
a run is reproducible.

Defaults follow the FMA setup of the seed's lab (Hehn & D'Andrea 2011): motion
capture at 200 Hz, ~30 ms total latency; noise 1 mm / 0.5 deg is issue 5's
accuracy baseline.

Fault injection (issue 3, "Fault injection in the SITL"): :meth:`set_silenced`
stops delivery (captures go on, so frame numbers show the gap) and
:meth:`set_offset` shifts one body's reported position.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from planner.config import param
from sitl.errors import SitlError

Pose = tuple[np.ndarray, np.ndarray]  # position (3,), quaternion (w, x, y, z), our frame


@dataclass(frozen=True)
class MocapConfig:
    """``[mocap]`` of ``sitl.toml``: the emulated OptiTrack system and its NatNet server."""

    rate_hz: float = param(
        200.0,
        unit="Hz",
        lo=50.0,
        hi=1000.0,
        doc="capture rate (sim time)",
        source="Hehn & D'Andrea 2011 (FMA): motion capture at 200 Hz",
    )
    noise_pos: float = param(
        0.001,
        unit="m",
        lo=0.0,
        hi=0.1,
        doc="std of the position noise, per axis",
        source="issue 5 accuracy baseline (1 mm)",
    )
    noise_ang: float = param(
        0.0087,
        unit="rad",
        lo=0.0,
        hi=0.2,
        doc="std of the attitude noise, per body axis",
        source="issue 5 accuracy baseline (0.5 deg)",
    )
    latency: float = param(
        0.03,
        unit="s",
        lo=0.0,
        hi=0.5,
        doc="capture to delivery delay (sim time)",
        source="Hehn & D'Andrea 2011 (FMA): ~30 ms total latency",
    )
    drop_prob: float = param(
        0.0, unit="-", lo=0.0, hi=0.99, doc="probability that a frame is not delivered"
    )
    outlier_prob: float = param(
        0.0, unit="-", lo=0.0, hi=0.5, doc="probability that a body's position is an outlier"
    )
    outlier_size: float = param(
        0.2, unit="m", lo=0.0, hi=5.0, doc="size of an outlier's position jump"
    )
    up_axis: str = param(
        "z",
        unit="-",
        choices=("z", "y"),
        doc="streamed up axis: ours (z) or Motive's default (y)",
        source="Motive streaming setting 'Up Axis'",
    )
    port: int = param(
        1510,
        unit="-",
        lo=0,
        hi=65535,
        doc="NatNet command port (0: any free port)",
        source="Motive default command port 1510",
    )
    address: str = param("127.0.0.1", unit="-", doc="address the NatNet server binds to")
    natnet_version: str = param(
        "3.1",
        unit="-",
        choices=("3.1", "4.1"),
        doc="NatNet bitstream version spoken",
        source="3.1: Motive 2.x, decoded exactly by the natnet PyPI package; 4.1: Motive 3.x",
    )
    client_timeout: float = param(
        5.0,
        unit="s",
        lo=0.5,
        hi=60.0,
        doc="wall time without a request after which a unicast client is forgotten",
    )


def default_bodies(vehicles: int = 1) -> list[tuple[str, int]]:
    """Rigid bodies of the world (HELPERS.md, NatNet): ``vehicle`` 1, ``pole`` 2,
    then ``vehicle2`` 3, ``vehicle3`` 4, ..."""
    if vehicles < 1:
        raise SitlError(f"mocap: vehicles = {vehicles} must be >= 1")
    return [("vehicle", 1), ("pole", 2)] + [(f"vehicle{i}", i + 1) for i in range(2, vehicles + 1)]


class BodyMeasurement(NamedTuple):
    """One body in one frame, our frame (Z up), plain floats (made at up to 1 kHz)."""

    name: str
    body_id: int
    p: tuple[float, float, float]
    q: tuple[float, float, float, float]  # (w, x, y, z)
    mean_error: float
    tracking_valid: bool


class MocapSample(NamedTuple):
    """One captured frame waiting for delivery (a NamedTuple: made at up to 1 kHz)."""

    frame_number: int
    t_capture: float
    t_due: float
    bodies: tuple[BodyMeasurement, ...]


class MocapModel:
    """Captures truth at the mocap rate and queues noisy frames for delivery."""

    def __init__(self, config: MocapConfig, bodies: list[tuple[str, int]], seed: int) -> None:
        names = [n for n, _ in bodies]
        ids = [i for _, i in bodies]
        if len(set(names)) != len(names) or len(set(ids)) != len(ids):
            raise SitlError(f"mocap bodies must have unique names and ids, got {bodies!r}")
        self.config = config
        self.bodies = list(bodies)
        self._rng = np.random.default_rng(seed)
        # the random numbers of _DRAW_BLOCK frames, drawn at once (one generator call per
        # block, not two per frame); frame j of the block takes the j-th share of each
        self._z: list[float] = []
        self._u: list[float] = []
        self._draw_next = _DRAW_BLOCK
        self._k_next = 0
        self._frame_number = 0
        self._queue: deque[MocapSample] = deque()
        self._silenced = False
        self._offsets: dict[str, tuple[float, float, float]] = {}
        self.stats = {
            "frames_captured": 0,
            "frames_dropped": 0,
            "frames_silenced": 0,
            "outliers": 0,
            "bodies_untracked": 0,
        }

    # ------------------------------------------------------------------ timing

    def next_capture_time(self, t: float, next_index: int | None = None) -> float:
        """The first capture instant k / rate_hz >= t not yet captured (or, with
        ``next_index``, with that as the index of the next capture: for planning ahead)."""
        rate = self.config.rate_hz
        k = max(self._k_next if next_index is None else next_index, math.ceil(t * rate - 1e-9))
        return k / rate

    @property
    def next_index(self) -> int:
        """Index k of the capture instant k / rate_hz that comes next (none before it)."""
        return self._k_next

    def index_after(self, t: float) -> int:
        """:attr:`next_index` once the capture at ``t`` is taken."""
        return math.floor(t * self.config.rate_hz + 1e-9) + 1

    def capture(self, t: float, poses: dict[str, Pose]) -> None:
        """Take one frame of the truth at sim time ``t``.

        A body missing from ``poses`` is reported as not tracked (Motive streams
        such a body with the tracking-valid flag cleared and a zero pose).
        """
        self._k_next = self.index_after(t)
        self._frame_number += 1
        self.stats["frames_captured"] += 1
        cfg = self.config
        n = len(self.bodies)
        # The same random numbers for every frame, so drops, silences and missing
        # bodies never shift the noise of later frames.
        j = self._draw_next
        if j == _DRAW_BLOCK:
            self._z = self._rng.standard_normal(_DRAW_BLOCK * n * 10).tolist()
            self._u = self._rng.random(_DRAW_BLOCK * (n + 1)).tolist()
            j = 0
        self._draw_next = j + 1
        z, u = self._z, self._u
        zo, uo = j * n * 10, j * (n + 1)  # this frame's numbers: z[zo + 10 i + c], u[uo + i]
        if self._silenced:
            self.stats["frames_silenced"] += 1
            return
        if u[uo + n] < cfg.drop_prob:
            self.stats["frames_dropped"] += 1
            return
        noise_pos, noise_ang = cfg.noise_pos, cfg.noise_ang
        measured = []
        for i, (name, body_id) in enumerate(self.bodies):
            pose = poses.get(name)
            if pose is None:
                self.stats["bodies_untracked"] += 1
                measured.append(BodyMeasurement(name, body_id, _ZERO3, _IDENTITY, 0.0, False))
                continue
            zi = z[zo + 10 * i : zo + 10 * i + 10]
            x, y, w = _floats(pose[0])
            x, y, w = x + noise_pos * zi[0], y + noise_pos * zi[1], w + noise_pos * zi[2]
            if u[uo + i] < cfg.outlier_prob:
                self.stats["outliers"] += 1
                d = math.sqrt(zi[6] ** 2 + zi[7] ** 2 + zi[8] ** 2) or 1.0
                k = cfg.outlier_size / d
                x, y, w = x + k * zi[6], y + k * zi[7], w + k * zi[8]
            offset = self._offsets.get(name)
            if offset is not None:
                x, y, w = x + offset[0], y + offset[1], w + offset[2]
            q = _perturb(pose[1], noise_ang * zi[3], noise_ang * zi[4], noise_ang * zi[5])
            measured.append(
                BodyMeasurement(name, body_id, (x, y, w), q, noise_pos * abs(zi[9]), True)
            )
        self._queue.append(
            MocapSample(self._frame_number, float(t), float(t) + cfg.latency, tuple(measured))
        )

    def queued(self) -> deque[MocapSample]:
        """The frames waiting for delivery, oldest (and first due) first; do not modify."""
        return self._queue

    def due(self, t_now: float) -> list[MocapSample]:
        """Pop the frames whose delivery time is <= ``t_now`` (oldest first)."""
        out = []
        while self._queue and self._queue[0].t_due <= t_now + 1e-9:
            out.append(self._queue.popleft())
        return out

    # ------------------------------------------------------------------ injection

    def set_silenced(self, silenced: bool) -> None:
        """Stop (True) or resume (False) delivering frames; captures go on."""
        self._silenced = bool(silenced)

    def set_offset(self, body_name: str, dp) -> None:
        """Shift ``body_name``'s reported position by ``dp`` (m, our frame); None clears."""
        if body_name not in {n for n, _ in self.bodies}:
            raise SitlError(f"mocap offset: unknown body {body_name!r}")
        if dp is None or not np.any(np.asarray(dp, dtype=float)):
            self._offsets.pop(body_name, None)
        else:
            self._offsets[body_name] = tuple(float(c) for c in np.asarray(dp).reshape(3))


def _floats(v) -> list[float]:
    if type(v) is list or type(v) is tuple:  # the SITL's poses: floats already
        return v
    return v.tolist() if isinstance(v, np.ndarray) else [float(c) for c in v]


_DRAW_BLOCK = 200  # frames per generator call (1 s at the default rate)
_ZERO3 = (0.0, 0.0, 0.0)
_IDENTITY = (1.0, 0.0, 0.0, 0.0)


def _perturb(q, rx: float, ry: float, rz: float) -> tuple[float, float, float, float]:
    """Unit ``q * exp(r)`` (w, x, y, z): a small rotation r in the body frame."""
    w1, x1, y1, z1 = _floats(q)
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        w2, x2, y2, z2 = 1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz
    else:
        k = math.sin(0.5 * angle) / angle
        w2, x2, y2, z2 = math.cos(0.5 * angle), k * rx, k * ry, k * rz
    w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    x = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    y = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    z = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / norm, x / norm, y / norm, z / norm)
