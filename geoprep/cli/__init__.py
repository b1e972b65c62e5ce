"""The ``geoprep`` command line: parse options, call a stage, map errors to exit codes.

One module per stage registers its commands on :data:`geoprep.cli.common.app`.
"""

from __future__ import annotations

import sys

from geoprep.shards.allocator import arrow_on_system_allocator

arrow_on_system_allocator()  # before pyarrow loads with the stages

# importing the command modules registers their commands
from geoprep.cli import demo, depth, gravity, segment, shards, synth, train  # noqa: E402,F401
from geoprep.cli.common import app  # noqa: E402

__all__ = ["app", "main"]


def main() -> None:
    """Console-script entry point."""
    app(prog_name="geoprep")


if __name__ == "__main__":
    sys.exit(main())
