"""Held-out evaluation during training: MAE/RMSE of the model with its sparse condition and with
the condition zeroed, against the barycentric-interpolation baseline, and ``predictions.png``."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ssd_jax.depth.interpolation import barycentric_interpolate, interpolate_batch
from ssd_jax.depth.metrics import mae_rmse
from ssd_jax.model import SSDModel
from ssd_jax.synthetic import HELD_OUT_DENSITY, HELD_OUT_POINTS_SEED

from .data.loader import sample_sparse

_PREDICT_CACHE: dict = {}

SCORE_KEYS = ("mae", "rmse", "interp_mae", "interp_rmse")  # what train.loop / train.run read, per mode
GT_KEYS = ("gt_min", "gt_max", "gt_mean")  # metres over the valid GT pixels of all the scenes scored
EXAMPLE_ROWS = 4  # scenes drawn in predictions.png


def _jitted_predict(model: SSDModel):
    """One compiled ``model.predict`` per model (evaluation runs several times per run); its last
    argument is the interpolated condition (None unless the model interpolates)."""
    if id(model) not in _PREDICT_CACHE:
        _PREDICT_CACHE[id(model)] = (model, jax.jit(lambda p, rgb, sp, v, s, sv, dense: model.predict(
            p, rgb, sp, v, s, sv, dense_proc=dense)))
    return _PREDICT_CACHE[id(model)][1]


def _predict(model: SSDModel, fwd, params, rgb: np.ndarray, sparse: np.ndarray, sp_mask: np.ndarray,
             zero_condition: bool) -> np.ndarray:
    cond_valid = np.zeros_like(sp_mask) if zero_condition else sp_mask
    dense = jnp.asarray(interpolate_batch(sparse[None], cond_valid[None])) if model.interpolates else None
    depth, _, _ = fwd(params, jnp.asarray(rgb), jnp.asarray(sparse[None]), jnp.asarray(cond_valid[None]),
                      jnp.asarray(sparse[None]), jnp.asarray(sp_mask[None]), dense)
    return np.asarray(depth[0])


def evaluate_modes(model: SSDModel, params, dataset, n: int, density: float = HELD_OUT_DENSITY,
                   seed: int = HELD_OUT_POINTS_SEED,
                   modes: tuple[str, ...] = ("condition", "zero_condition"), examples: int = EXAMPLE_ROWS) -> dict:
    """One pass over the first ``n`` held-out scenes (points drawn once per scene at ``density``),
    the model run in each of ``modes`` ("condition": with the sparse points; "zero_condition": the
    same model with the condition zeroed). Returns ``{mode: scores}``, each scores dict holding
    :data:`SCORE_KEYS` (metres, mean over scenes; ``interp_*``: the barycentric baseline, the same
    in every mode) and :data:`GT_KEYS`, and ``"examples"``: the first ``examples`` scenes as dicts
    ``{index, rgb, sparse, gt, interp, pred (condition), pred_zero (zero_condition)}``, gt 0 where
    it is not valid. An empty dict for no dataset."""
    if dataset is None:
        return {}
    unknown = set(modes) - {"condition", "zero_condition"}
    if unknown or not modes:
        raise ValueError(f"modes must be among 'condition', 'zero_condition', got {modes!r}")
    fwd = _jitted_predict(model)
    errs: dict = {m: ([], []) for m in (*modes, "interp")}
    gt_sum, gt_n, gt_lo, gt_hi = 0.0, 0, np.inf, -np.inf
    shown = []
    for i in range(min(n, len(dataset))):
        s = dataset.load(i)
        sp_mask = sample_sparse(s["valid"], density, np.random.default_rng([seed, i]))
        sparse = np.where(sp_mask, s["depth"], 0.0).astype(np.float32)
        rgb = s["rgb"].astype(np.float32)[None] / 127.5 - 1.0
        gt = np.where(s["valid"], s["depth"], 0.0)
        g = gt[np.isfinite(gt) & (gt > 0)]
        if g.size:
            gt_sum, gt_n = gt_sum + float(g.sum(dtype=np.float64)), gt_n + g.size
            gt_lo, gt_hi = min(gt_lo, float(g.min())), max(gt_hi, float(g.max()))
        interp = barycentric_interpolate(sparse)
        ex = {"index": i, "rgb": s["rgb"], "sparse": sparse, "gt": gt, "interp": interp}
        outs = {"interp": interp}
        for m in modes:
            outs[m] = _predict(model, fwd, params, rgb, sparse, sp_mask, zero_condition=m == "zero_condition")
            ex["pred" if m == "condition" else "pred_zero"] = outs[m]
        for m, pred in outs.items():
            mae, rmse, _ = mae_rmse(pred, gt)
            errs[m][0].append(mae)
            errs[m][1].append(rmse)
        if len(shown) < examples:
            shown.append(ex)
    if not errs["interp"][0]:
        return {}
    interp = {"interp_mae": float(np.mean(errs["interp"][0])), "interp_rmse": float(np.mean(errs["interp"][1]))}
    gt_stats = ({"gt_min": gt_lo, "gt_max": gt_hi, "gt_mean": gt_sum / gt_n} if gt_n else dict.fromkeys(GT_KEYS, float("nan")))
    out: dict = {m: {"mae": float(np.mean(errs[m][0])), "rmse": float(np.mean(errs[m][1])), **interp, **gt_stats}
                 for m in modes}
    out["examples"] = shown
    out["maes"] = {m: [float(x) for x in errs[m][0]] for m in modes}  # per scene, in order
    return out


def evaluate(model: SSDModel, params, dataset, n: int, density: float = HELD_OUT_DENSITY, seed: int = HELD_OUT_POINTS_SEED,
             zero_condition: bool = False, examples: int = EXAMPLE_ROWS) -> dict:
    """Held-out scores of one mode (:func:`evaluate_modes`): :data:`SCORE_KEYS` and
    :data:`GT_KEYS`, metres, and ``"examples"``."""
    mode = "zero_condition" if zero_condition else "condition"
    ev = evaluate_modes(model, params, dataset, n, density, seed, modes=(mode,), examples=examples)
    return {**ev[mode], "examples": ev["examples"]} if ev else {}


def _panel_mae(pred: np.ndarray, gt: np.ndarray) -> str:
    mae = mae_rmse(pred, gt)[0]
    return f"MAE {mae:.3f} m"


def save_predictions_png(path: str | Path, examples: list, *, value_range: tuple[float, float] | None = None,
                         rows: int = EXAMPLE_ROWS) -> list[list[str]]:
    """One held-out scene per row (the first ``rows`` of :func:`evaluate_modes`'s examples): RGB,
    the sparse input (the points on a dark background), GT, the prediction, the prediction with
    the condition zeroed (when the example has it), the barycentric interpolation (grey: outside
    the points' hull, scored as 0 m), one shared depth colour bar in metres (``value_range``, or
    the row's GT 2nd..98th percentile), then ``|prediction - GT|`` on valid GT with its own colour
    bar. Depth panels are titled with their MAE (the same :func:`mae_rmse` as the scores).
    Returns each row's panel titles."""
    from matplotlib.colors import Normalize

    from ssd_jax.depth.visualize import DEPTH_CMAP, depth_cmap, depth_value_range, draw_points, new_figure, show_depth

    examples = list(examples)[:rows]
    if not examples:
        raise ValueError("no examples to draw")
    h, w = examples[0]["gt"].shape
    dpi = 100
    # Inches: each panel at about its native size (64 px maps drawn ~2 in wide, wide ones at most 3.2 in).
    pw = float(np.clip(w / dpi, 2.0, 3.2))
    ph = max(pw * h / w, 1.0)
    pw = ph * w / h if pw * h / w < 1.0 else pw
    left, right, bottom, gap, title_h, row_gap = 0.08, 0.08, 0.08, 0.10, 0.42, 0.12
    bar_gap, bar_w, bar_labels = 0.08, 0.13, 0.62
    bar_block = bar_gap + bar_w + bar_labels
    n_depth = 1 + 1 + 1 + 1 + int(any("pred_zero" in e for e in examples)) + 1  # RGB sparse GT pred [zero] interp
    fw = left + n_depth * pw + (n_depth - 1) * gap + bar_block + pw + bar_block + right
    row_h = title_h + ph + row_gap
    fh = bottom + len(examples) * row_h
    fig = new_figure(fw, fh, dpi)
    cmap, err_cmap = depth_cmap(DEPTH_CMAP), depth_cmap("magma")
    pixel_px = pw * dpi / w  # rows of another size are fitted into the same panels

    def axes_at(x: float, y: float, width: float, height: float):
        return fig.add_axes([x / fw, y / fh, width / fw, height / fh])

    def bar(mappable, x: float, y: float, label: str):
        b = fig.colorbar(mappable, cax=axes_at(x + bar_gap, y, bar_w, ph))
        b.set_label(label, fontsize=9)
        b.ax.tick_params(labelsize=8)

    all_titles = []
    for r, ex in enumerate(examples):
        gt = np.asarray(ex["gt"], np.float64)
        valid = np.isfinite(gt) & (gt > 0)
        gt_shown = np.where(valid, gt, np.nan)
        norm = Normalize(*depth_value_range(gt, value_range, valid=valid))
        pred = np.asarray(ex["pred"], np.float64)
        panels = [("rgb", f"RGB\nscene {ex.get('index', r)}"), ("sparse", None),
                  ("gt", f"GT\n{gt[valid].min():.2f} .. {gt[valid].max():.2f} m" if valid.any() else "GT\nno valid pixel"),
                  ("pred", f"prediction\n{_panel_mae(pred, gt)}")]
        if "pred_zero" in ex:
            panels.append(("pred_zero", f"no condition\n{_panel_mae(ex['pred_zero'], gt)}"))
        panels.append(("interp", f"interpolation\n{_panel_mae(ex['interp'], gt)}"))
        y = bottom + (len(examples) - 1 - r) * row_h
        x, titles = left, []
        for key, title in panels:
            ax = axes_at(x, y, pw, ph)
            if key == "rgb":
                ax.imshow(ex["rgb"], interpolation="nearest")
                ax.set_axis_off()
            elif key == "sparse":
                ax.imshow(np.zeros(np.shape(ex["sparse"])), cmap="gray", vmin=0, vmax=1, interpolation="nearest")
                ax.set_axis_off()
                title = f"sparse input\n{draw_points(ax, ex['sparse'], norm, cmap, pixel_px)} points"
            else:
                img = ex[key] if key != "gt" else gt_shown
                if key == "interp":
                    img = np.where(np.asarray(img) > 0, img, np.nan)  # 0: outside the hull
                im = show_depth(ax, img, norm, cmap)
            ax.set_title(title, fontsize=9, pad=3, linespacing=1.15)
            titles.append(title)
            x += pw + (gap if key != panels[-1][0] else 0.0)
        bar(im, x, y, "depth [m]")
        x += bar_block
        err = np.where(valid, np.abs(pred - gt), np.nan)
        finite = np.isfinite(err)
        err_hi = float(np.percentile(err[finite], 98)) if finite.any() else 1.0
        ax = axes_at(x, y, pw, ph)
        im = show_depth(ax, err, Normalize(0.0, max(err_hi, 1e-3)), err_cmap)
        rmse = mae_rmse(pred, gt)[1]
        title = f"|prediction - GT|\nRMSE {rmse:.3f} m"
        ax.set_title(title, fontsize=9, pad=3, linespacing=1.15)
        titles.append(title)
        bar(im, x + pw, y, "|error| [m]")
        all_titles.append(titles)
    fig.savefig(path, format="png", dpi=dpi)
    return all_titles
