"""Process settings: the persistent compile cache, XLA:CPU flags and heap, CLI logging; several
processes as one run (``distributed``, ``hosts``)."""
