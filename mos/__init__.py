"""Scan2Map moving object segmentation (MapMOS) on PyTorch (a compiled core for the CPU's hot loops), CPU or GPU.

    >>> from mos import ScanToMapMOS
    >>> model = ScanToMapMOS.from_checkpoint("mapmos.pt")        # ScanToMapMOS(): default.pt, once it ships
    >>> scan_logits, map_logits = model.predict(scan, local_map, map_scan_indices)
    >>> moving = scan_logits > 0

mos.sparse is the sparse 4D convolution library, mos.network the MinkUNet14, mos.checkpoint the
weights format and the MapMOS converter (`mosmap convert-mapmos`).
"""

from mos.config import MOSConfig
from mos.network import MinkUNet14
from mos.predictor import ScanToMapMOS

__all__ = ["MOSConfig", "MinkUNet14", "ScanToMapMOS"]
