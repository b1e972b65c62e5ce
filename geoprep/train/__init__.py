"""Self-supervised depth training with SIGL (the paper's Sect. III): model, losses, trainer.

Pure torch cores (one concern per module, shapes in docstrings) and the training loop
over an abstract batch source. No file format here: the trainer takes any iterable of
batch dicts (see :mod:`geoprep.train.batch`).
"""
