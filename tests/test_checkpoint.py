"""Checkpoints: round trips, atomic saves, refusals with clear messages."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from modules_hw.catalog import BODY, DEFAULT_CATALOG, LEG, Catalog
from modules_hw.design import Design
from policy.checkpoint import (
    CheckpointError,
    check_design,
    fresh_policy_checkpoint,
    load_checkpoint,
    make_manifest,
    save_checkpoint,
)
from policy.gnn import GNNConfig, ModularGNN
from policy.graph import GraphBatch
from policy.layouts import model_in_dims
from policy.model import DynamicsModel
from policy.train_model import build_core

TINY = GNNConfig(internal=16, message=8, lstm_hidden=8, hidden=32, mlp_layers=1)


def _model_ckpt(path: Path, arch: str = "gnn") -> tuple[DynamicsModel, Path]:
    torch.manual_seed(0)
    model = DynamicsModel(DEFAULT_CATALOG, build_core(arch, DEFAULT_CATALOG, ["lwllwl"], TINY))
    with torch.no_grad():
        model.get_buffer("in_std_leg").fill_(2.0)
    manifest = make_manifest("model", arch, DEFAULT_CATALOG, TINY, designs=["lwllwl"],
                             normalisation={"enabled": True})
    return model, save_checkpoint(path, model, manifest)


@pytest.mark.parametrize("arch", ["gnn", "hc-mlp", "trunk-mlp"])
def test_model_checkpoint_round_trip(tmp_path: Path, arch: str) -> None:
    model, path = _model_ckpt(tmp_path / "ckpt", arch)
    loaded, manifest = load_checkpoint(path, kind="model")
    assert manifest["arch"] == arch and manifest["designs"] == ["lwllwl"]
    assert isinstance(loaded, DynamicsModel)
    for (k, v), (k2, v2) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(v, v2)
    design = Design.from_name("lwllwl")
    graph = GraphBatch.repeat(design, 3)
    s = torch.randn(3, graph.flat_dim(0, model.state_dims))
    a = torch.randn(3, design.num_joints)
    torch.testing.assert_close(loaded.step(graph, s, a), model.step(graph, s, a))


def test_policy_checkpoint_and_overwrite_is_atomic(tmp_path: Path) -> None:
    path = fresh_policy_checkpoint(tmp_path / "policy", config=TINY)
    net, manifest = load_checkpoint(path, kind="policy")
    assert isinstance(net, ModularGNN) and manifest["trained"] is False
    assert manifest["goal_limits"] == {"max_speed": 0.314, "max_yaw_rate": 1.1}
    fresh_policy_checkpoint(path, config=TINY, seed=1)  # overwrite in place
    net2, _ = load_checkpoint(path)
    assert not torch.equal(next(net.parameters()), next(net2.parameters()))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy"]  # no temp dirs left


def test_wrong_kind_and_missing_files_are_refused(tmp_path: Path) -> None:
    _, path = _model_ckpt(tmp_path / "ckpt")
    with pytest.raises(CheckpointError, match="holds a model checkpoint, but a policy checkpoint is needed"):
        load_checkpoint(path, kind="policy")
    with pytest.raises(CheckpointError, match="manifest.json is missing"):
        load_checkpoint(tmp_path / "nowhere")
    (path / "weights.pt").unlink()
    with pytest.raises(CheckpointError, match="weights.pt is missing"):
        load_checkpoint(path)


def test_corrupt_files_are_refused(tmp_path: Path) -> None:
    _, path = _model_ckpt(tmp_path / "ckpt")
    (path / "weights.pt").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="cannot be read .* corrupt"):
        load_checkpoint(path)
    (path / "manifest.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(path)


def test_weights_that_do_not_fit_are_refused(tmp_path: Path) -> None:
    _, path = _model_ckpt(tmp_path / "ckpt")
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["config"]["hidden"] = 48
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CheckpointError, match="do not fit the manifest's architecture"):
        load_checkpoint(path)


def test_pickled_code_is_never_executed(tmp_path: Path) -> None:
    _, path = _model_ckpt(tmp_path / "ckpt")
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):  # type: ignore[no-untyped-def]
            return (marker.write_text, ("x",))

    torch.save({"x": Evil()}, path / "weights.pt")
    with pytest.raises(CheckpointError):
        load_checkpoint(path)
    assert not marker.exists()


def test_design_with_unknown_module_type_is_refused(tmp_path: Path) -> None:
    legs_only = Catalog((BODY, LEG))
    torch.manual_seed(0)
    net = ModularGNN(legs_only, {"body": 8, "leg": 6}, {"body": 0, "leg": 6}, TINY)
    path = save_checkpoint(tmp_path / "legs", net, make_manifest("policy", "gnn", legs_only, TINY))
    loaded, manifest = load_checkpoint(path, kind="policy")
    check_design(manifest, Design.from_name("llllll"))
    with pytest.raises(CheckpointError, match="no networks for module type 'wheel' .*module 'p2'"):
        check_design(manifest, Design.from_name("lwllwl"))
    assert set(loaded.state_dict()) == set(net.state_dict())
    assert model_in_dims(legs_only) == {"body": 9, "leg": 9}
