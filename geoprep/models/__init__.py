"""Models shipped with geoprep (data files; see ``README.md`` in this folder)."""

from pathlib import Path

DEMO_SEGMENTER = Path(__file__).resolve().parent / "demo_segmenter.onnx"
"""A small segmenter trained on geoprep's synthetic drives (Cityscapes 19 train ids, ONNX
with preprocessing metadata), made by ``pipelines/train_demo_segmenter.py``. For the demo
chain and tests only: it has never seen a real image."""

DEMO = "demo"
"""The name that ``--model`` takes for :data:`DEMO_SEGMENTER`."""


def model_path(name: str | Path) -> Path:
    """A ``--model`` value as a path: ``demo`` is the bundled demo segmenter, anything else
    a path to an ONNX file (a file named ``demo`` must be written ``./demo``)."""
    return DEMO_SEGMENTER if str(name) == DEMO else Path(name)
