"""Depth-map maths: normalisation, the least-squares metric fit, interpolation, metrics, colour maps."""
