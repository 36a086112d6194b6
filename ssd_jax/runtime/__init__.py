"""Process settings: the persistent compile cache, XLA:CPU flags and heap, CLI logging."""
