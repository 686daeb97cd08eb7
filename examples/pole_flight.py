"""Free flight of the pole after its release, with and without air drag.

From a release state of the 2D throw model (vehicle position and velocity, pole
tilt alpha and tilt rate alpha_dot; defaults: the seed's Fig. 5 release in
``configs/throw.toml``) the pole's free-flight state s_p = (p, v, n, Omega),
eq. (24), is built by ``planner.flight.release_state`` and integrated by
``planner.flight.predict_flight`` with the drag of eqs. (10)-(15)
(coefficients from ``configs/pole.toml``, scaled by ``--drag-scale``) and
without it. Printed for both: the apex of the pole's centre, the moment the
lower tip comes down through ``--catch-height``, and where the pole's lowest
point touches the ground.

Positions are in the plan's frame (origin at the hover point where the throw
starts, x forward, z up); the ground is ``--start-height`` below that origin.

Run::

    python examples/pole_flight.py
    python examples/pole_flight.py --vz 6.0 --drag-scale 5
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from planner.config import PoleConfig, ThrowConfig, load_spec, resolve_file
from planner.errors import PlannerError
from planner.flight import predict_flight, release_state


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", metavar="DIR|FILE", help="config directory (default configs/)")
    parser.add_argument("--x", type=float, help="vehicle x at release, m (throw.toml s_T)")
    parser.add_argument("--z", type=float, help="vehicle z at release, m")
    parser.add_argument("--vx", type=float, help="vehicle vx at release, m/s")
    parser.add_argument("--vz", type=float, help="vehicle vz at release, m/s")
    parser.add_argument("--alpha", type=float, help="pole tilt from the vertical, rad")
    parser.add_argument("--alpha-dot", type=float, help="pole tilt rate, rad/s")
    parser.add_argument("--drag-scale", type=float, default=1.0, help="x pole.toml drag (1.0)")
    parser.add_argument("--start-height", type=float, default=2.0, help="m above ground (2.0)")
    parser.add_argument("--catch-height", type=float, default=1.0, help="m, plan frame (1.0)")
    args = parser.parse_args(argv)
    if not args.drag_scale >= 0:
        parser.error(f"--drag-scale {args.drag_scale} must be >= 0")

    try:
        pole = load_spec(PoleConfig, resolve_file(args.config, "pole.toml"))
        throw = load_spec(ThrowConfig, resolve_file(args.config, "throw.toml"))
        x, z, vx, vz, _theta, alpha, alpha_dot = throw.s_T
        given = (args.x, args.z, args.vx, args.vz, args.alpha, args.alpha_dot)
        defaults = (x, z, vx, vz, alpha, alpha_dot)
        x, z, vx, vz, alpha, alpha_dot = (
            d if g is None else g for g, d in zip(given, defaults, strict=True)
        )
        s_p = release_state(x, z, vx, vz, alpha, alpha_dot, pole.L)
        k = args.drag_scale
        dragged = dataclasses.replace(
            pole, c_z=k * pole.c_z, c_xy=k * pole.c_xy, c_rot=k * pole.c_rot
        )
        runs = {
            "no drag": predict_flight(s_p, pole, args.catch_height, -args.start_height, drag=False),
            "drag": predict_flight(s_p, dragged, args.catch_height, -args.start_height),
        }
    except PlannerError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1

    print(
        f"release: vehicle at x = {x:.3f} m, z = {z:.3f} m, v = ({vx:.3f}, {vz:.3f}) m/s; "
        f"pole alpha = {alpha:.3f} rad, alpha_dot = {alpha_dot:.3f} rad/s, L = {pole.L:g} m"
    )
    print(
        f"pole centre at release: x = {s_p[0]:.3f} m, z = {s_p[2]:.3f} m, "
        f"v = ({s_p[3]:.3f}, {s_p[5]:.3f}) m/s"
    )
    columns = ("apex z", "apex x", "apex t", "catch x", "catch t", "land x", "land t")
    print(f"{'':8s} " + " ".join(f"{c:>8s}" for c in columns))
    for name, f in runs.items():
        catch_x = f"{f.tip_position[0]:8.3f}" if f.tip_time is not None else f"{'-':>8s}"
        catch_t = f"{f.tip_time:8.3f}" if f.tip_time is not None else f"{'-':>8s}"
        land_x = f"{f.landing_position[0]:8.3f}" if f.landing_time is not None else f"{'-':>8s}"
        land_t = f"{f.landing_time:8.3f}" if f.landing_time is not None else f"{'-':>8s}"
        print(
            f"{name:8s} {f.apex_position[2]:8.3f} {f.apex_position[0]:8.3f} {f.apex_time:8.3f} "
            f"{catch_x} {catch_t} {land_x} {land_t}"
        )
    print("(m and s after the release; catch: the lower tip descends through the catch height)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
