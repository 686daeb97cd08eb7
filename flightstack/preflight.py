"""Before the vehicle flies: the motion capture's noise, measured while nothing moves.

Between arming and OFFBOARD the vehicle stands still (on the ground, or held in hover
by the experimenter's hand, as the SITL's hover start does), so what its and the pole's
rigid bodies do from frame to frame is the mocap's noise. The estimator's gates and
its release test assume ``[estimator] noise_pos`` and ``noise_ang``: a filter that
expects much less noise than it gets takes a balanced pole for a released one and
aborts the balance. This says so before the flight, in numbers.

Frame-to-frame differences leave a slow drift (a hand) out; medians leave an outlier
frame out: for white noise of std s per axis, a position difference has std s sqrt(2)
per axis, and the rotation between two frames has a Maxwell-distributed angle with
scale s sqrt(2), whose median is 1.5382 s sqrt(2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MIN_FRAMES = 50  # frames of each body before a verdict (0.25 s at 200 Hz)
_MAD_TO_STD = 1.4826  # std of a normal distribution / its median absolute deviation
_MAXWELL_MEDIAN = 1.5382  # median of the Maxwell distribution / its scale


@dataclass(frozen=True)
class StillNoise:
    """Measured noise of the bodies while still: position (m) and attitude (rad), per axis."""

    pos: float
    ang: float
    frames: int


class StillNoiseMeter:
    """Collects the bodies' poses while the vehicle is still; :meth:`noise` estimates."""

    def __init__(self, bodies: tuple[str, ...]) -> None:
        self.bodies = bodies
        self._poses: dict[str, list[tuple[tuple, tuple]]] = {b: [] for b in bodies}

    def frame(self, frame) -> None:
        """One mocap frame (``flightstack.mocap.MocapFrame``); untracked bodies are skipped."""
        for name in self.bodies:
            pose = frame.bodies.get(name)
            if pose is not None and pose.tracking_valid:
                self._poses[name].append((tuple(pose.p), tuple(pose.q)))

    def noise(self) -> StillNoise | None:
        """The largest per-axis noise among the bodies, or None with too few frames."""
        pos, ang, n = [], [], 0
        for poses in self._poses.values():
            if len(poses) < MIN_FRAMES:
                continue
            n = max(n, len(poses))
            p = np.array([pp for pp, _ in poses])
            q = np.array([qq for _, qq in poses])
            q /= np.linalg.norm(q, axis=1, keepdims=True)
            d = np.diff(p, axis=0)
            mad = np.median(np.abs(d - np.median(d, axis=0)), axis=0)
            pos.append(float(np.max(mad)) * _MAD_TO_STD / math.sqrt(2.0))
            # rotation angle between consecutive frames: 2 acos |<q_k, q_k+1>|
            dot = np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=1)), 0.0, 1.0)
            angle = 2.0 * np.arccos(dot)
            ang.append(float(np.median(angle)) / (_MAXWELL_MEDIAN * math.sqrt(2.0)))
        if not pos:
            return None
        return StillNoise(max(pos), max(ang), n)


def noise_warning(noise: StillNoise, noise_pos: float, noise_ang: float, factor: float = 2.0):
    """The warning's text when the measured noise is ``factor`` times what the estimator
    assumes or more (None otherwise)."""
    if noise.pos < factor * noise_pos and noise.ang < factor * noise_ang:
        return None
    return (
        f"mocap noise while still: {noise.pos * 1000:.1f} mm, {math.degrees(noise.ang):.2f} deg "
        f"per axis ({noise.frames} frames), the estimator assumes [estimator] noise_pos "
        f"{noise_pos * 1000:.1f} mm, noise_ang {math.degrees(noise_ang):.2f} deg: set them to "
        "your motion capture's, or a balanced pole may look released"
    )
