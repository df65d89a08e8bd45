"""Calibration: images + joints -> keypoints -> visibility -> PnP (single frame or batch)."""
