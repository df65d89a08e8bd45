"""Metrics (ADD, AUC, IoU), reports and plots."""
