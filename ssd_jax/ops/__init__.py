"""Convolution backends: the dispatch (which algorithm per conv), Winograd and im2col."""
