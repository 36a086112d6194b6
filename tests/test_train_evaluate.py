"""train.evaluate: the held-out scores of both modes in one pass, and predictions.png's panels."""

import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from ssd_jax.depth.interpolation import barycentric_interpolate
from ssd_jax.depth.metrics import mae_rmse
from ssd_jax.synthetic import render_scene
from train.evaluate import evaluate, evaluate_modes, save_predictions_png


class _Model:
    """Predicts the mean of its condition's points everywhere (3 m with none), plus the RGB's red
    channel / 10: the zero-condition prediction differs from the conditioned one."""

    interpolates = False

    def predict(self, params, rgb, sparse, valid, s, sv, dense_proc=None):
        n = valid.sum()
        mean = jnp.where(n > 0, (sparse * valid).sum() / jnp.maximum(n, 1), 3.0)
        return mean + params["scale"] * rgb[..., 0], None, None


class _Scenes:
    def __init__(self, n, h=32, w=48):
        self.scenes = []
        for i in range(n):
            rgb, depth = render_scene(i, "room", h, w, 10_000)
            valid = np.isfinite(depth) & (depth > 0)
            valid[:4, :6] = False  # a hole in the GT
            self.scenes.append({"rgb": rgb, "depth": depth.astype(np.float32), "valid": valid})

    def __len__(self):
        return len(self.scenes)

    def load(self, i):
        return self.scenes[i]


def _title_mae(title: str) -> float:
    return float(title.split("MAE ")[1].split(" m")[0])


def test_one_pass_scores_both_modes_and_the_gt_range():
    data, params = _Scenes(3), {"scale": jnp.float32(0.1)}
    ev = evaluate_modes(_Model(), params, data, n=5, density=0.05, seed=7)
    cond, zero = ev["condition"], ev["zero_condition"]
    assert set(cond) == set(zero) == {"mae", "rmse", "interp_mae", "interp_rmse", "gt_min", "gt_max", "gt_mean"}
    assert len(ev["examples"]) == 3 and [e["index"] for e in ev["examples"]] == [0, 1, 2]
    gts = [np.where(s["valid"], s["depth"], 0.0) for s in data.scenes]
    pooled = np.concatenate([g[g > 0] for g in gts])
    assert cond["gt_min"] == pytest.approx(pooled.min()) and cond["gt_max"] == pytest.approx(pooled.max())
    assert cond["gt_mean"] == pytest.approx(pooled.mean(), rel=1e-6)
    for key, mode in (("pred", cond), ("pred_zero", zero)):
        maes = [mae_rmse(e[key], e["gt"])[0] for e in ev["examples"]]
        assert mode["mae"] == pytest.approx(np.mean(maes))
    assert cond["interp_mae"] == zero["interp_mae"] == pytest.approx(
        np.mean([mae_rmse(barycentric_interpolate(e["sparse"]), e["gt"])[0] for e in ev["examples"]]))
    rgb0 = data.scenes[0]["rgb"][..., 0] / 127.5 - 1.0
    np.testing.assert_allclose(ev["examples"][0]["pred_zero"], 3.0 + 0.1 * rgb0, rtol=1e-5)  # no condition: 3 m
    assert cond["mae"] != zero["mae"]
    # One mode alone: the same numbers, the examples capped.
    single = evaluate(_Model(), params, data, 5, density=0.05, seed=7, zero_condition=True, examples=1)
    assert {k: single[k] for k in zero} == pytest.approx(zero) and len(single["examples"]) == 1
    assert "pred_zero" in single["examples"][0] and "pred" not in single["examples"][0]
    assert evaluate_modes(_Model(), params, None, 3) == {} and evaluate(_Model(), params, None, 3) == {}


def test_predictions_png_panels_titles_and_size(tmp_path):
    data, params = _Scenes(5), {"scale": jnp.float32(0.1)}
    ev = evaluate_modes(_Model(), params, data, n=5, density=0.05, examples=5)
    assert len(ev["examples"]) == 5
    titles = save_predictions_png(tmp_path / "p.png", ev["examples"])
    assert len(titles) == 4  # at most 4 rows
    for r, row in enumerate(titles):
        assert [t.split("\n")[0] for t in row] == ["RGB", "sparse input", "GT", "prediction", "no condition",
                                                   "interpolation", "|prediction - GT|"]
        ex = ev["examples"][r]
        assert row[0] == f"RGB\nscene {r}"
        assert row[1] == f"sparse input\n{int((ex['sparse'] > 0).sum())} points"
        assert _title_mae(row[3]) == pytest.approx(mae_rmse(ex["pred"], ex["gt"])[0], abs=5e-4)
        assert _title_mae(row[4]) == pytest.approx(mae_rmse(ex["pred_zero"], ex["gt"])[0], abs=5e-4)
        assert _title_mae(row[5]) == pytest.approx(mae_rmse(ex["interp"], ex["gt"])[0], abs=5e-4)
    # Every example drawn: the titles' mean MAE is the score (to the titles' 3 decimals).
    three = ev["examples"][:3]
    t3 = save_predictions_png(tmp_path / "p3.png", three)
    ev3 = evaluate_modes(_Model(), params, data, n=3, density=0.05)
    assert np.mean([_title_mae(r[3]) for r in t3]) == pytest.approx(ev3["condition"]["mae"], abs=5e-4)
    assert np.mean([_title_mae(r[4]) for r in t3]) == pytest.approx(ev3["zero_condition"]["mae"], abs=5e-4)
    assert np.mean([_title_mae(r[5]) for r in t3]) == pytest.approx(ev3["condition"]["interp_mae"], abs=5e-4)
    w4, h4 = Image.open(tmp_path / "p.png").size
    w3, h3 = Image.open(tmp_path / "p3.png").size
    assert w4 == w3 and h4 > h3 > 3 * 200 * 32 / 48  # one more row; 48 x 32 maps drawn 200 px wide or more
    assert w3 >= 7 * 200
    # Examples without a zero-condition prediction: one panel fewer, a narrower figure.
    cond_only = evaluate(_Model(), params, data, 2, density=0.05)["examples"]
    t2 = save_predictions_png(tmp_path / "p2.png", cond_only, value_range=(1, 8))
    assert [len(r) for r in t2] == [6, 6] and Image.open(tmp_path / "p2.png").size[0] < w3
    with pytest.raises(ValueError, match="no examples"):
        save_predictions_png(tmp_path / "none.png", [])
