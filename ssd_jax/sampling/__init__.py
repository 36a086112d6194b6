"""Multi-step diffusion sampling for the Marigold baselines (the SSD method itself takes one step)."""
