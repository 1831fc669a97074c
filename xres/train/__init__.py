"""Training XRCNet with strong supervision: pair sampling (data), the loss, the loop."""
