"""``robotd train --stage model`` end to end in a subprocess, then resumed."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from modules_hw.design import Design
from policy.checkpoint import load_checkpoint
from policy.data import save_rollouts, synthetic_rollouts
from policy.model import DynamicsModel


def _train(*args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "robotd.cli", "train", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def test_train_model_writes_a_checkpoint_and_resumes(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    for i, name in enumerate(["wnwwnw", "lwllwl"]):
        save_rollouts(data / f"{name}.npz", synthetic_rollouts(Design.from_name(name), 20, 20, seed=i))
    out = tmp_path / "model"
    common = ["--stage", "model", "--data", str(data), "--designs", "wnwwnw,lwllwl", "--out", str(out),
              "--batch", "16", "--hidden", "32", "--internal", "16", "--message", "8", "--layers", "1",
              "--val-every", "10", "--seq-every", "10", "--threads", "1", "--quiet", "--json"]
    first = _train(*common, "--steps", "20")
    assert first.returncode == 0, first.stderr
    result = json.loads(first.stdout.strip().splitlines()[-1])
    assert result["step"] == 20 and set(result["designs"]) == {"wnwwnw", "lwllwl"}
    model, manifest = load_checkpoint(out, kind="model")
    assert isinstance(model, DynamicsModel) and manifest["step"] == 20
    assert manifest["train_episodes"] == {"wnwwnw": 18, "lwllwl": 18}
    assert manifest["train_config"]["nll_beta"] == 0.0
    second = _train(*common, "--steps", "30", "--resume", "--nll-beta", "0.5")
    assert second.returncode == 0, second.stderr
    _, manifest = load_checkpoint(out, kind="model")
    assert manifest["step"] == 30
    assert manifest["evaluation"]["step"] == 30
    assert manifest["train_config"]["nll_beta"] == 0.5


def test_train_reports_missing_data_and_bad_options(tmp_path: Path) -> None:
    missing = _train("--stage", "model", "--data", str(tmp_path), "--designs", "llllll", "--out", str(tmp_path / "m"))
    assert missing.returncode == 2 and "robotd collect" in missing.stderr
    half = _train("--config", str(tmp_path / "x.toml"))
    assert half.returncode == 2 and "--config FILE and --run DIR" in half.stderr
    none = _train()
    assert none.returncode == 2 and "--stage model" in none.stderr
    beta = _train("--stage", "model", "--data", str(tmp_path), "--designs", "llllll", "--out", str(tmp_path / "m"),
                  "--nll-beta", "2")
    assert beta.returncode == 2 and "--nll-beta must lie in [0, 1], got 2.0" in beta.stderr
