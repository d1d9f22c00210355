"""The action-response probe: its figures, and a model that knows nothing scoring zero on real PyBullet."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design
from policy.gnn import GNNConfig
from policy.model import DynamicsModel
from policy.model_probe import action_response, mpc_score, response_figures
from policy.train_model import build_core


def test_figures_of_known_displacements() -> None:
    sim = np.array([[0.1, -0.2, 0.5], [0.3, 0.1, -0.4], [-0.2, 0.05, 0.3]])
    r2, gain, rms = response_figures(sim, 0.5 * sim)
    np.testing.assert_allclose(gain, 0.5)
    np.testing.assert_allclose(r2, 0.75)
    np.testing.assert_allclose(rms, np.sqrt((sim**2).mean(0)))
    r2, gain, _ = response_figures(sim, np.zeros_like(sim))
    np.testing.assert_allclose(gain, 0.0)
    np.testing.assert_allclose(r2, 0.0)
    r2, gain, _ = response_figures(sim, -sim)
    np.testing.assert_allclose(gain, -1.0)
    np.testing.assert_allclose(r2, -3.0)


def _still_model(name: str) -> DynamicsModel:
    core = build_core("gnn", DEFAULT_CATALOG, [name], GNNConfig(hidden=16, internal=8, message=4, lstm_hidden=4))
    with torch.no_grad():
        for pname, p in core.named_parameters():
            if ".out." in pname:
                p.zero_()  # every predicted delta is exactly 0: the model never moves
    return DynamicsModel(DEFAULT_CATALOG, core, normalise=False).eval()


def test_a_model_that_predicts_no_change_has_no_response() -> None:
    res = action_response(_still_model("wnwwnw"), Design.from_name("wnwwnw"), samples=6, steps=6)
    assert res.sim_rms[2] > 0.02  # constant random actions do turn the car in PyBullet
    assert res.gain == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    assert max(res.r2) <= 1e-9



def test_mpc_on_a_model_that_predicts_no_change_does_not_move_the_robot() -> None:
    """Planning on a model with no response finds no control worth its cost: the metric is about 0."""
    mean, per_goal = mpc_score(_still_model("wnwwnw"), Design.from_name("wnwwnw"), iters=(2, 1), replans=1)
    assert len(per_goal) == 6
    assert abs(mean) < 0.05 and max(abs(v) for v in per_goal) < 0.1, per_goal


def test_probe_refuses_a_malformed_mpc_iterations_pair(capsys: pytest.CaptureFixture[str]) -> None:
    from policy.model_probe import main

    for bad in ("3", "12,x", "0,4"):
        with pytest.raises(SystemExit) as exc:
            main(["--model", "unused", "--design", "wnwwnw", "--mpc", "--mpc-iters", bad])
        assert exc.value.code == 2
        assert f"--mpc-iters {bad!r}: give two positive counts" in capsys.readouterr().err
