"""convert.verify_marigold: Marigold-DC's state after each guided step against the torch reference."""

import json

import pytest

from convert.verify_marigold import main

pytestmark = pytest.mark.parity


def test_guided_steps_match_torch_step_by_step(tmp_path, capsys):
    out = tmp_path / "dc.json"
    assert main(["--configs", "tiny", "--size", "40x32", "--steps", "3", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["timesteps"] == [999, 666, 332]  # trailing
    first, last = res["first"], res["last"]
    assert first["latent"] <= 1e-5 and first["scale"] <= 1e-5 and first["shift"] <= 1e-5
    assert max(last["latent"], last["scale"], last["shift"], res["depth"]) <= 1e-4
    # the optimisation moves scale and shift (Adam's first step is lr = 0.005 in size)
    assert abs(abs(first["scale_value"] - 1) - 0.005) < 1e-6 and abs(abs(first["shift_value"] - 1) - 0.005) < 1e-6
    assert last["scale_value"] != first["scale_value"]
    assert "OK" in capsys.readouterr().out
