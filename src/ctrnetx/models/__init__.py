"""Networks: keypoint heatmaps + segmentation + part visibility, and visibility classifiers."""
