"""Scan2Map moving object segmentation (MapMOS) in pure PyTorch."""
