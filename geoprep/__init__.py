"""geoprep: data preparation for geo-supervised depth prediction on KITTI."""

__version__ = "0.1.0"
