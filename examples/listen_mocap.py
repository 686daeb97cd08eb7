"""Listen to a NatNet (OptiTrack Motive) server and print the rigid bodies it streams.

Uses the flight stack's own client, ``flightstack.mocap.MocapClient``: it sends
NAT_CONNECT, reads the server info and the model definitions (rigid-body names),
then ``poll()`` returns each new ``MocapFrame`` with its capture time on our
clock. Positions are in our frame I (x forward, y left, z up; ``--up-axis y``
converts Motive's default Y-up stream), quaternions (w, x, y, z).

Against a server::

    python examples/listen_mocap.py 127.0.0.1:1510 --frames 20

e.g. Motive in unicast mode, or the SITL in real time
(``flightstack sitl --realtime --natnet 127.0.0.1:1510``; in lockstep the SITL
streams only while a MAVLink client drives its clock).

Without one, ``--self-test`` starts the SITL's NatNet server
(``sitl.natnet_server.NatNetMocap``) in this process on a free port, feeds it
a made-up hover (vehicle circling slowly at 2 m, pole balanced on it) in real
time, and listens to that::

    python examples/listen_mocap.py --self-test --frames 5
"""

from __future__ import annotations

import argparse
import math
import select
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from flightstack.mocap import MocapClient, MocapError, MocapFrame, parse_address
from planner import frames

#: One clock for the client and the self-test server: seconds since the script started.
T0 = time.monotonic()


def now() -> float:
    return time.monotonic() - T0


@contextmanager
def self_test_server(pole_length: float = 1.24) -> Iterator[tuple[str, int]]:
    """The SITL's NatNet server on a free loopback port, streaming a made-up hover."""
    from sitl.mocap import MocapConfig, default_bodies
    from sitl.natnet_server import NatNetMocap

    server = NatNetMocap(MocapConfig(port=0), default_bodies(), seed=1)
    stop = threading.Event()

    def poses(t: float) -> dict:
        p_q = np.array([0.3 * math.cos(0.5 * t), 0.3 * math.sin(0.5 * t), 2.0])
        q_q = frames.quat_from_axis_angle([0.0, 0.0, 1.0], 0.5 * t)
        tilt = 0.05 * math.sin(2.0 * t)  # the pole sways about y
        n = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
        q_p = frames.quat_from_axis_angle([0.0, 1.0, 0.0], tilt)
        return {"vehicle": (p_q, q_q), "pole": (p_q + 0.5 * pole_length * n, q_p)}

    def serve() -> None:
        last = -1.0
        while not stop.is_set():
            t = now()
            while (tc := server.next_capture_time(last + 1e-9)) <= t:
                server.capture(tc, poses(tc))
                last = tc
            server.service(t)
            time.sleep(0.001)

    thread = threading.Thread(target=serve, name="natnet-self-test", daemon=True)
    thread.start()
    try:
        yield server.address
    finally:
        stop.set()
        thread.join(2.0)
        server.close()


def print_frame(frame: MocapFrame) -> None:
    latency_ms = 1e3 * (frame.t_receive - frame.t_capture)
    parts = []
    for name, b in frame.bodies.items():
        tilt = math.degrees(math.acos(np.clip(frames.quat_to_rotmat(b.q)[2, 2], -1.0, 1.0)))
        flag = "" if b.tracking_valid else " (not tracked)"
        parts.append(
            f"{name} [{b.p[0]:+.3f} {b.p[1]:+.3f} {b.p[2]:+.3f}] m tilt {tilt:4.1f} deg{flag}"
        )
    print(
        f"frame {frame.frame_number:6d} t {frame.t_capture:8.3f} s ({latency_ms:4.1f} ms ago)  "
        + "  ".join(parts)
    )


def listen(address: tuple[str, int], n_frames: int, up_axis: str, timeout: float) -> int:
    with MocapClient(server=address, now=now, up_axis=up_axis) as client:
        info = client.connect(timeout=timeout)
        version = ".".join(map(str, info.natnet_version))
        names = ", ".join(f"{name} (id {i})" for i, name in sorted(client.body_names.items()))
        print(f"connected to {info.app_name} at {address[0]}:{address[1]}, NatNet {version}")
        print(f"rigid bodies: {names}")
        got = 0
        deadline = time.monotonic() + timeout
        while got < n_frames:
            if time.monotonic() > deadline:
                print(f"only {got} of {n_frames} frames within {timeout:g} s", file=sys.stderr)
                return 1
            select.select([client.fileno()], [], [], 0.1)
            for frame in client.poll()[: n_frames - got]:
                print_frame(frame)
                got += 1
        s = client.stats
        print(
            f"client counters: {s['frames']} frames, {s['dropped']} dropped, "
            f"{s['duplicates']} duplicates, {s['out_of_order']} out of order, "
            f"{s['malformed']} malformed"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("server", nargs="?", help="NatNet server host:port (command port)")
    parser.add_argument("--self-test", action="store_true", help="listen to an in-process server")
    parser.add_argument("--frames", type=int, default=10, help="frames to print (10)")
    parser.add_argument("--up-axis", choices=("z", "y"), default="z", help="server's up axis (z)")
    parser.add_argument("--timeout", type=float, default=5.0, help="wall seconds to wait (5)")
    args = parser.parse_args(argv)
    if (args.server is None) == (not args.self_test):
        parser.error("give a server host:port or --self-test (not both)")
    if args.frames < 1:
        parser.error("--frames must be >= 1")
    try:
        if args.self_test:
            with self_test_server() as address:
                return listen(address, args.frames, args.up_axis, args.timeout)
        return listen(parse_address(args.server), args.frames, args.up_axis, args.timeout)
    except MocapError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
