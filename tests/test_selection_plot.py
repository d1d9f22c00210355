"""policy.selection_plot: candidates ranked on the validation goals, set beside their test figures."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from policy.goals import TEST_GOAL_NAMES
from policy.selection_plot import main, pair_figures, ranking


def _evaluation(train: float, transfer: float, hexapod: float, goals: list[str]) -> dict[str, object]:
    return {"goals": goals, "means": {"train": train, "transfer": transfer, "all": (12 * train + 132 * transfer) / 144},
            "designs": {"llllll": {"mean": hexapod}}, "min_transfer": 0.1}


TEST = list(TEST_GOAL_NAMES)
VAL = ["v1", "v2", "v3"]


def test_ranking_takes_the_validation_figure_alone(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import matplotlib.image

    # a is ahead on the test goals, b on the validation goals: b is the choice
    rows = {"a": pair_figures(_evaluation(0.74, 0.62, 0.72, TEST), _evaluation(0.66, 0.54, 0.70, VAL)),
            "b": pair_figures(_evaluation(0.73, 0.60, 0.74, TEST), _evaluation(0.69, 0.55, 0.74, VAL))}
    assert ranking(rows) == ["b", "a"]
    assert rows["a"]["test"]["transfer"] == 0.62 and rows["b"]["validation"]["llllll"] == 0.74
    files = {}
    for label, (t, v) in {"a": ((0.74, 0.62, 0.72), (0.66, 0.54, 0.70)),
                          "b": ((0.73, 0.60, 0.74), (0.69, 0.55, 0.74))}.items():
        files[label] = (tmp_path / f"{label}_test.json", tmp_path / f"{label}_val.json")
        files[label][0].write_text(json.dumps(_evaluation(*t, TEST)))
        files[label][1].write_text(json.dumps(_evaluation(*v, VAL)))
    out = tmp_path / "sel.png"
    assert main([str(out), f"a={files['a'][0]}", f"b={files['b'][0]}", "--validation", f"a={files['a'][1]}",
                 "--validation", f"b={files['b'][1]}"]) == 0
    assert matplotlib.image.imread(out).shape[1] > 800  # three panels
    rows_out = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| a") or
                line.startswith("| b")]
    assert rows_out[0].startswith("| b | 0.5617 | 0.6900 / 0.5500 / 0.740 | 0.7300 / 0.6000 / 0.740 |")


def test_wrong_goal_sets_and_unpaired_candidates_are_refused(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match="x validation: not an evaluation on validation goals"):
        pair_figures(_evaluation(0.7, 0.6, 0.7, TEST), _evaluation(0.7, 0.6, 0.7, TEST), "x")
    with pytest.raises(ValueError, match="x test: not an evaluation on the test goals"):
        pair_figures(_evaluation(0.7, 0.6, 0.7, VAL), _evaluation(0.7, 0.6, 0.7, VAL), "x")
    train_only = {"goals": TEST, "means": {"train": 0.7, "all": 0.7}, "designs": {"llllll": {"mean": 0.7}}}
    with pytest.raises(ValueError, match="no figure for transfer: evaluate on --designs all"):
        pair_figures(train_only, _evaluation(0.7, 0.6, 0.7, VAL))
    t, v = tmp_path / "t.json", tmp_path / "v.json"
    t.write_text(json.dumps(_evaluation(0.7, 0.6, 0.7, TEST)))
    v.write_text(json.dumps(_evaluation(0.7, 0.6, 0.7, VAL)))
    with pytest.raises(SystemExit):
        main([str(tmp_path / "x.png"), f"a={t}", f"b={t}", "--validation", f"a={v}"])
    assert "b has one only" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(tmp_path / "x.png"), f"a={t}", "--validation", f"a={v}", "--chosen", "c"])
    assert "--chosen 'c' is not one of the candidates: a" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
