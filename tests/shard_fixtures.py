"""Synthetic workdirs for the build-shards tests (see :mod:`geoprep.stages.oracle`)."""

from geoprep.stages.oracle import synth_workdir

__all__ = ["synth_workdir"]
