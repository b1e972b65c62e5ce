"""Pure geometry on numpy arrays: rotations, gravity, plane fits, horizon lines."""
