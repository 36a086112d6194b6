"""XLA:CPU flags for this model: which fusions XLA hands to YNNPACK.

By default (jax 0.10) XLA:CPU gives YNNPACK each dot, each reduce and some convolutions.
Measured on this model (2-core x86 CPU, fp32, 256x256 forward):

- **Loading an executable from the persistent cache.** XLA:CPU finds each YNNPACK fusion's HLO
  instruction by scanning every instruction of the module, so the load grows with (YNNPACK
  fusions) x (instructions). Under the default this model had ~820 YNNPACK fusions (338 dots,
  ~400 GroupNorm sums, 49 convolutions); a second process then loaded the forward in 0.165 of the
  first compile's time, 0.136 without the dots in YNNPACK, 0.093 without the dots and the sums.
- **Speed.** XLA's own dot (Eigen) ran the forward ~5% faster than YNNPACK's; GroupNorm's sums
  ran ~9% slower in XLA's own loops than in YNNPACK (13.0 vs 12.0 s per forward, both without
  YNNPACK's dots). So ``-individual_dot`` alone is the faster setting for a long-running process,
  and this default (no dots, no sums) the one that starts fast.

- **Backward passes.** Without YNNPACK's dots, XLA:CPU's own dot runs the backward's form,
  ``dx = dy @ W.T`` (contracting the weight's output axis), 2-6x slower than YNNPACK does at the
  skinny shapes of a UNet on small maps: ``[48, 10240] @ W.T`` 65 ms against 12 ms, and the UNet's
  forward + backward to its input at 256x192 took 4.6 s against 2.6 s with XLA's defaults; one
  Marigold-DC guided step (E, UNet and D forward + backward, the last decode) 15.0 s against 12.9 s,
  while SSD's forward took 7.7 s against 8.1 s. So a process that differentiates keeps XLA's
  defaults (``differentiates``).

``XLA_FLAGS`` is read once, when JAX starts its CPU backend, so the inference and evaluation
entry points set it in their process before that (``cpu_process.reexec_with_cpu_settings``), unless
the process differentiates: ``train.run``, Marigold-DC (``--method marigold-dc``) and
``eval.timing`` with ``--train`` or ``--methods ...marigold-dc``. In your own script, set it before
the first JAX computation.
"""

from __future__ import annotations

YNN_FUSION_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
YNN_FUSION_TYPES = "-reduce,-individual_dot"  # remove these from XLA's default list
SETTING = f"{YNN_FUSION_FLAG}={YNN_FUSION_TYPES}"
OPT_OUT = "SSD_JAX_DEFAULT_XLA_FLAGS"  # set to 1 to keep XLA's defaults


DIFFERENTIATING_METHODS = ("marigold-dc",)  # methods whose inference back-propagates (guided sampling)


def differentiates(methods, train: bool = False) -> bool:
    """Whether a process running ``methods`` (names as ``ssd_jax.infer --method``; with ``train``
    also an optimizer step) back-propagates, and so should keep XLA's defaults rather than
    ``SETTING`` (see the module's note on backward passes)."""
    return train or any(m in DIFFERENTIATING_METHODS for m in methods)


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
