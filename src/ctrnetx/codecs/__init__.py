"""Keypoint heatmap encoding and decoding (argmax, soft-argmax, DARK)."""
