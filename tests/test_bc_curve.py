"""The cloning learning-curve figure is drawn from its JSON, and the committed one reads."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from policy.bc_curve import main, plot_curves

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_the_committed_curves_draw_into_a_png(tmp_path: Path) -> None:
    series = json.loads((DOCS / "bc_curve.json").read_text())
    assert {"base", "runs48"} <= series.keys()
    for s in series.values():
        assert all({"step", "metric_train", "val_loss"} <= row.keys() for row in s["rows"])
    out = plot_curves(series, tmp_path / "curve.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_a_series_without_rows_fields_is_an_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"x": {"rows": [{"step": 1}]}}))
    with pytest.raises(KeyError, match="metric_train"):
        main([str(bad), str(tmp_path / "bad.png")])
