"""Weight averages of policy checkpoints (policy.average)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design
from policy.average import average_checkpoints, main
from policy.checkpoint import CheckpointError, load_checkpoint, make_manifest, save_checkpoint
from policy.gnn import GNNConfig
from policy.policy_net import build_policy
from policy.runtime import PolicyRunner

SMALL = GNNConfig(internal=8, message=4, lstm_hidden=6, hidden=16, mlp_layers=2, n_int=2)


def _policy(path: Path, seed: int, config: GNNConfig = SMALL) -> Path:
    torch.manual_seed(seed)
    net = build_policy(DEFAULT_CATALOG, config)
    evaluation = {"means": {"train": 0.5}}
    return save_checkpoint(path, net, make_manifest("policy", "gnn", DEFAULT_CATALOG, config, dt=1 / 12,
                                                    trained=True, evaluation=evaluation))


def test_the_average_holds_the_weighted_mean_of_every_tensor_and_runs(tmp_path: Path) -> None:
    a, b, c = (_policy(tmp_path / n, s) for n, s in (("a", 1), ("b", 2), ("c", 3)))
    nets = [load_checkpoint(p, kind="policy")[0].state_dict() for p in (a, b, c)]
    out = average_checkpoints([a, b, c], tmp_path / "soup")
    soup, manifest = load_checkpoint(out, kind="policy")
    for key, value in soup.state_dict().items():
        torch.testing.assert_close(value, (nets[0][key] + nets[1][key] + nets[2][key]) / 3)
    assert "evaluation" not in manifest and [p["policy"] for p in manifest["averaged"]] == [str(a), str(b), str(c)]
    assert str(a) in manifest["note"]
    # weighted: 3/4 of a and 1/4 of b, through the command
    assert main(["--policy", str(a), "--policy", str(b), "--weight", "0.75", "--weight", "0.25",
                 "--out", str(tmp_path / "w")]) == 0
    weighted = load_checkpoint(tmp_path / "w", kind="policy")[0].state_dict()
    for key, value in weighted.items():
        torch.testing.assert_close(value, 0.75 * nets[0][key] + 0.25 * nets[1][key])
    # the daemon's runner takes it for a design (its layout checked against the design)
    assert PolicyRunner.from_checkpoint(out, Design.from_name("wnwwnw")).limits.dt == pytest.approx(1 / 12)
    assert json.loads((out / "manifest.json").read_text())["trained"] is True


def test_checkpoints_that_cannot_be_averaged_are_refused_by_name(tmp_path: Path) -> None:
    a, b = _policy(tmp_path / "a", 1), _policy(tmp_path / "b", 2)
    wide = _policy(tmp_path / "wide", 3, GNNConfig(internal=8, message=4, lstm_hidden=6, hidden=20, mlp_layers=2,
                                                    n_int=2))
    with pytest.raises(CheckpointError, match=r"wide differs from .*a in config"):
        average_checkpoints([a, wide], tmp_path / "out")
    with pytest.raises(ValueError, match="two checkpoints or more"):
        average_checkpoints([a], tmp_path / "out")
    with pytest.raises(ValueError, match=r"one weight per checkpoint, summing to 1; got \[0.5, 0.6\]"):
        average_checkpoints([a, b], tmp_path / "out", [0.5, 0.6])
    with pytest.raises(CheckpointError, match="manifest.json is missing"):
        average_checkpoints([a, tmp_path / "nowhere"], tmp_path / "out")
    with pytest.raises(SystemExit):
        main(["--policy", str(a), "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()  # nothing written by a refused average
