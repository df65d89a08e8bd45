"""Episode format, dataset loaders and the synthetic dataset writer."""
