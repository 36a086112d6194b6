"""The speed harness: ssd-jax against the torch references, forward, train step and compile time
(``python -m speed.timing``), Marigold-DC's guided step part by part (``speed.dc_parts``) and
the fusion variants (``speed.variants``). Each table is printed with the host it ran on
(``speed.host``). It builds on ``ssd_jax`` and the torch references in ``convert``; nothing
imports it."""
