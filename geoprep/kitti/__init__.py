"""Readers for the KITTI raw dataset layout (calibration, OXTS, timestamps, Velodyne)."""
