"""Stages: walk frames, call the maths and the I/O, own progress, error policy and summary."""
