"""Scan2Map moving object segmentation (MapMOS) in pure PyTorch."""

from mos.config import MOSConfig
from mos.network import MinkUNet14
from mos.predictor import ScanToMapMOS

__all__ = ["MOSConfig", "MinkUNet14", "ScanToMapMOS"]
