"""Semantic segmentation with ONNX models: the model contract, preprocessing, inference,
category maps, and (with the ``export`` extra) helpers to export torch models."""
