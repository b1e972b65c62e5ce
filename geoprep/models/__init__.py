"""Models shipped with geoprep (data files; see ``README.md`` in this folder)."""

from pathlib import Path

DEMO_SEGMENTER = Path(__file__).resolve().parent / "demo_segmenter.onnx"
"""A small segmenter trained on geoprep's synthetic drives (Cityscapes 19 train ids, ONNX
with preprocessing metadata), made by ``pipelines/train_demo_segmenter.py``. For the demo
chain and tests only: it has never seen a real image."""
