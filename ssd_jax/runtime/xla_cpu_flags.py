"""XLA:CPU flags for this model: which fusions XLA hands to YNNPACK.

By default XLA:CPU gives YNNPACK each dot, each reduce and some convolutions. ``SETTING`` keeps
YNNPACK for the convolutions only:

- **Cache loads.** XLA:CPU finds each YNNPACK fusion's HLO instruction by scanning every
  instruction of the module, so loading an executable from the persistent cache grows with
  (YNNPACK fusions) x (instructions); this model has hundreds of them (dots and GroupNorm's sums).
- **Speed.** XLA's own dot runs this model's forward faster than YNNPACK's; GroupNorm's sums run
  a little slower in XLA's loops, and dropping them still makes the process start faster.
- **Backward passes.** XLA's own dot runs the backward's form, ``dx = dy @ W.T``, several times
  slower than YNNPACK at a UNet's skinny shapes, so a process that differentiates keeps XLA's
  defaults.

The figures and their commands are in ``docs/performance.md``. ``XLA_FLAGS`` is read once, when
JAX starts its CPU backend, so the entry points set it in their process before that
(``cpu_process.reexec_with_cpu_settings``), each telling it whether the process differentiates
(``train.run``; a method with ``differentiates``, Marigold-DC; ``speed.timing`` with ``--train``
or such a method). In your own script, set it before the first JAX computation.
"""

from __future__ import annotations

YNN_FUSION_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
YNN_FUSION_TYPES = "-reduce,-individual_dot"  # remove these from XLA's default list
SETTING = f"{YNN_FUSION_FLAG}={YNN_FUSION_TYPES}"
OPT_OUT = "SSD_JAX_DEFAULT_XLA_FLAGS"  # set to 1 to keep XLA's defaults


def ynn_flags_environment(environ: dict, on_cpu: bool) -> dict | None:
    """``environ`` with ``SETTING`` appended to ``XLA_FLAGS``, or ``None`` where nothing should
    change: not on CPU, ``XLA_FLAGS`` already names the flag (the user's choice, or this module's
    after a re-run) or ``SSD_JAX_DEFAULT_XLA_FLAGS`` set to 1."""
    flags = environ.get("XLA_FLAGS", "")
    if not on_cpu or environ.get(OPT_OUT, "0") not in ("", "0"):
        return None
    if any(f.split("=", 1)[0] == YNN_FUSION_FLAG for f in flags.split()):
        return None
    return {**environ, "XLA_FLAGS": f"{flags} {SETTING}".strip()}
