"""policy.window_plot: reads model_probe and robotd eval JSON, averages over the design set, writes a PNG."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from policy.window_plot import main, policy_series, teacher_series


def _files(tmp_path: Path) -> tuple[Path, Path]:
    teacher = tmp_path / "teacher.jsonl"
    teacher.write_text("\n".join(json.dumps({"design": n, "mpc_metric": v, "mpc_per_goal": [v] * 6,
                                             "mpc_per_window": [v + 0.1, v - 0.1]})
                                 for n, v in (("wnwwnw", 0.6), ("llllll", 0.2))) + "\n")
    policy = tmp_path / "eval.json"
    policy.write_text(json.dumps({"designs": {
        "wnwwnw": {"mean": 0.5, "per_goal": [0.5, 0.4, 0.6, 0.5, 0.4, 0.6], "flipped": 0, "per_window": [0.7, 0.3]},
        "llllll": {"mean": 0.1, "per_goal": [0.1] * 6, "flipped": 0, "per_window": [0.1, 0.1]}}}))
    return teacher, policy


def test_series_are_means_over_the_designs(tmp_path: Path) -> None:
    teacher, policy = _files(tmp_path)
    w, g = teacher_series(teacher, ["wnwwnw", "llllll"])
    np.testing.assert_allclose(w, [0.5, 0.3])
    np.testing.assert_allclose(g, [0.4] * 6)
    w, g = policy_series(policy, ["wnwwnw", "llllll"])
    np.testing.assert_allclose(w, [0.4, 0.2])
    np.testing.assert_allclose(g, [0.3, 0.25, 0.35, 0.3, 0.25, 0.35])
    with pytest.raises(ValueError, match="no windows for lnllnl"):
        policy_series(policy, ["wnwwnw", "lnllnl"])


def test_command_writes_a_png_and_names_what_is_missing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    teacher, policy = _files(tmp_path)
    out = tmp_path / "plot.png"
    assert main([str(out), "--teacher", f"MPC={teacher}", f"student={policy}", "--designs", "wnwwnw,llllll"]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(SystemExit):
        main([str(out), f"student={policy}", "--designs", "train"])
    assert "no windows for" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(out), str(policy)])
    assert "give LABEL=FILE" in capsys.readouterr().err
