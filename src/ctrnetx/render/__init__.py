"""Synthetic rendering (pybullet) and differentiable silhouettes (torch)."""
