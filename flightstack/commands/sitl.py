"""`flightstack sitl`: run the SITL emulator (PX4-style MAVLink vehicle + NatNet mocap).

The only flightstack module that imports ``sitl`` (besides ``demo``, which starts it
as a subprocess). The flags are the SITL's own, see :mod:`sitl.cli`.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from sitl.cli import add_arguments as sitl_arguments

    sitl_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from sitl.cli import run as sitl_run

    return sitl_run(args)
