"""The Flax networks, parameter names 1:1 with diffusers': SD2 VAE, Marigold UNet, conditional decoder D_C."""
