"""Synthetic multi-altitude worlds with exact ground truth (``cvdsfm synth``).

A georeferenced street scene (ground texture, roads, box buildings, poles, trees) is ray cast
into ground-vehicle and drone images, a satellite orthophoto GeoTIFF, noisy GPS and headings,
and written as a dataset folder plus rosbag2 bags. Entry point: :func:`writer.generate`.
"""

from cvdsfm_ros.core.synth.config import PRESETS, SynthConfig

__all__ = ['PRESETS', 'SynthConfig']
