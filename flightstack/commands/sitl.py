"""`flightstack sitl` (not implemented yet)."""

from __future__ import annotations

import argparse

from flightstack.errors import FlightstackError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    pass


def run(args: argparse.Namespace) -> int:
    raise FlightstackError("'sitl' is not implemented yet")
