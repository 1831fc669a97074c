"""Figures. Plotting functions take arrays loaded from the store, never a model."""
