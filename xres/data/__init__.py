"""Datasets and image IO. Each dataset is one module behind the interface in ``base``."""
