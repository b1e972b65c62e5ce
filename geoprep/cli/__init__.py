"""The ``geoprep`` command line: parse options, call a stage, map errors to exit codes.

One module per stage registers its commands on :data:`geoprep.cli.common.app`.
"""

from __future__ import annotations

import sys

from geoprep.cli import demo, depth, gravity, segment, shards, synth  # noqa: F401  (registers commands)
from geoprep.cli import train  # noqa: F401,E402  (registers train, evaluate)
from geoprep.cli.common import app

__all__ = ["app", "main"]


def main() -> None:
    """Console-script entry point."""
    app(prog_name="geoprep")


if __name__ == "__main__":
    sys.exit(main())
