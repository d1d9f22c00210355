"""policy.targets_plot: the figures read from robotd eval --json, and the PNG."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from policy.targets_plot import TARGETS, figures, main


def _evaluation(train: float, transfer: float, hexapod: float, car: float, worst: float) -> dict[str, object]:
    return {"means": {"train": train, "transfer": transfer, "all": 0.0}, "min_transfer": worst,
            "designs": {"llllll": {"mean": hexapod}, "wnwwnw": {"mean": car}, "wlwlwl": {"mean": worst}}}


def test_figures_and_the_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import matplotlib.image

    got = figures(_evaluation(0.72, 0.6, 0.74, 0.79, 0.3))
    assert got == {"12 training designs": 0.72, "132 transfer designs": 0.6, "hexapod llllll": 0.74,
                   "car wnwwnw": 0.79, "worst transfer design": 0.3}
    assert set(got) == set(TARGETS)
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_evaluation(0.72, 0.6, 0.74, 0.79, 0.3)))
    b.write_text(json.dumps(_evaluation(0.70, 0.62, 0.71, 0.81, -0.1)))
    out = tmp_path / "targets.png"
    assert main([str(out), f"first={a}", f"second={b}"]) == 0
    image = matplotlib.image.imread(out)
    assert image.shape[0] > 150 and image.shape[1] > 1000  # five panels side by side
    assert "second: 12 training designs 0.700, 132 transfer designs 0.620" in capsys.readouterr().out


def test_an_evaluation_of_the_training_designs_alone_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no figure for transfer, wnwwnw: evaluate on --designs all"):
        figures({"means": {"train": 0.7}, "min_transfer": None, "designs": {"llllll": {"mean": 0.7}}})
    train = tmp_path / "train.json"
    train.write_text(json.dumps({"means": {"train": 0.7}, "min_transfer": None, "designs": {}}))
    with pytest.raises(SystemExit):
        main([str(tmp_path / "x.png"), f"train={train}"])
    with pytest.raises(SystemExit):
        main([str(tmp_path / "x.png"), str(train)])  # no label
    assert not (tmp_path / "x.png").exists()
