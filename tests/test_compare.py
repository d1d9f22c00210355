"""policy.compare: paired figures of a candidate against a base, checked against hand-computed values,
and the refusals of pairs that did not run the same goals on the same designs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from policy import compare, eval_report
from policy.evaluate import DesignResult

# training designs: llllll (6 legs), wnwwnw (the car, no legs); transfer designs: lllllw (5 legs), wwwwwl (1 leg)
BASE = {"llllll": 0.70, "wnwwnw": 0.80, "lllllw": 0.40, "wwwwwl": 0.60}
CAND = {"llllll": 0.75, "wnwwnw": 0.80, "lllllw": 0.50, "wwwwwl": 0.55}
VELOCITIES = [[0.2, 0.0, 0.0], [0.0, 0.2, 0.0]]


def _write(path: Path, means: dict[str, float], goals: tuple[str, ...] = ("v1", "v2"),
           velocities: list[list[float]] | None = None, flipped: int = 0) -> Path:
    results = [DesignResult(n, (m - 0.1, m + 0.1), flipped if n == "lllllw" else 0, goals=goals)
               for n, m in means.items()]
    doc = {**eval_report.to_json(results), "goal_velocities": velocities or VELOCITIES}  # as robotd eval --json
    path.write_text(json.dumps(doc))
    return path


def test_paired_figures_match_hand_computed_values(tmp_path: Path) -> None:
    base = compare.load_evaluation(f"base={_write(tmp_path / 'a.json', BASE)}")
    cand = compare.load_evaluation(f"cand={_write(tmp_path / 'b.json', CAND, flipped=2)}")
    out = compare.compare(base, cand, bar=0.03, legs=True)
    d = np.array([0.05, 0.0, 0.10, -0.05])  # llllll, wnwwnw, lllllw, wwwwwl
    assert out["sets"]["all"]["diff"] == pytest.approx(d.mean())
    assert out["sets"]["all"]["stderr"] == pytest.approx(d.std(ddof=1) / 2)
    assert (out["sets"]["all"]["higher"], out["sets"]["all"]["lower"]) == (2, 1)
    assert out["sets"]["train"]["base"] == pytest.approx(0.75) and out["sets"]["train"]["diff"] == pytest.approx(0.025)
    assert out["sets"]["transfer"]["candidate"] == pytest.approx(0.525)
    assert out["sets"]["transfer"]["diff"] == pytest.approx(0.025)
    assert sorted(out["by_legs"]) == [0, 1, 5, 6]
    assert out["by_legs"][1]["diff"] == pytest.approx(-0.05) and out["by_legs"][6]["diff"] == pytest.approx(0.05)
    assert out["flipped"] == {"base": 0, "candidate": 2}
    assert out["clears_bar"] is False  # +0.025 < 0.03
    assert compare.compare(base, cand, bar=0.02)["clears_bar"] is True
    text = compare.to_text(out)
    assert "| all | 4 | 0.6250 | 0.6500 | +0.0250 ± " in text and "| 1 leg | 1 |" in text
    assert "does not reach the bar of +0.0300" in text and "llllll: 0.700 -> 0.750" in text


def test_csv_and_multi_policy_files(tmp_path: Path) -> None:
    results = [DesignResult(n, (m, m), 0, goals=("v1", "v2")) for n, m in CAND.items()]
    (tmp_path / "cand.csv").write_text(eval_report.to_csv(results))
    both = {"policy": json.loads(_write(tmp_path / "a.json", BASE).read_text()),
            "hc-mlp": json.loads(_write(tmp_path / "b.json", CAND).read_text())}
    (tmp_path / "both.json").write_text(json.dumps(both))
    base = compare.load_evaluation(f"{tmp_path / 'both.json'}#policy")
    assert base.label == "both#policy" and base.means == pytest.approx(BASE)
    cand = compare.load_evaluation(str(tmp_path / "cand.csv"))  # no velocities in a CSV: names must match
    assert compare.compare(base, cand)["sets"]["all"]["diff"] == pytest.approx(0.025)
    with pytest.raises(ValueError, match="holds the policies policy, hc-mlp: name one"):
        compare.load_evaluation(str(tmp_path / "both.json"))
    with pytest.raises(ValueError, match="no policy 'mlp'"):
        compare.load_evaluation(f"{tmp_path / 'both.json'}#mlp")


def test_pairs_that_did_not_run_the_same_goals_or_designs_are_refused(tmp_path: Path) -> None:
    base = compare.load_evaluation(str(_write(tmp_path / "a.json", BASE)))
    other_names = compare.load_evaluation(str(_write(tmp_path / "b.json", CAND, goals=("+x", "+y"))))
    with pytest.raises(ValueError, match="not the same goal set"):
        compare.compare(base, other_names)
    other_seed = compare.load_evaluation(str(_write(tmp_path / "c.json", CAND, velocities=[[0.2, 0, 0], [0, 0.1, 0]])))
    with pytest.raises(ValueError, match="share goal names but not their velocities"):
        compare.compare(base, other_seed)
    fewer = compare.load_evaluation(str(_write(tmp_path / "d.json", {k: CAND[k] for k in ("llllll", "wnwwnw")})))
    with pytest.raises(ValueError, match="lacks lllllw, wwwwwl the designs of a"):
        compare.compare(base, fewer)


def test_bad_files_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "x.json").write_text("{not json")
    (tmp_path / "nan.json").write_text(json.dumps({"goals": ["v1"], "designs": {"llllll": {"mean": None}}}))
    (tmp_path / "other.json").write_text(json.dumps({"means": {}}))
    for name, message in [("x.json", "not JSON"), ("nan.json", "design 'llllll' has no finite 'mean'"),
                          ("other.json", "not the output of robotd eval --json"), ("gone.json", "no such file")]:
        with pytest.raises(ValueError, match=message):
            compare.load_evaluation(str(tmp_path / name))
    a = _write(tmp_path / "a.json", BASE)
    with pytest.raises(SystemExit):
        compare.main([str(a)])
    assert "give a base and at least one candidate" in capsys.readouterr().err
    assert compare.main([str(a), str(_write(tmp_path / "b.json", CAND)), "--bar", "0.001", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["clears_bar"] is True and printed["candidate"] == "b"


def test_real_evaluations_from_robotd_eval(tmp_path: Path) -> None:
    import subprocess
    import sys

    from policy.checkpoint import fresh_policy_checkpoint

    ckpt = fresh_policy_checkpoint(tmp_path / "policy")

    def evaluate(name: str, *extra: str) -> Path:
        proc = subprocess.run([sys.executable, "-m", "robotd.cli", "eval", "--policy", str(ckpt), "--designs",
                               "wnwwnw,lnllnl", "--windows", "1", "--workers", "1", "--out", str(tmp_path / name),
                               "--quiet", "--json", "--goals", "validation", "--goal-count", "2", *extra],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        (tmp_path / f"{name}.json").write_text(proc.stdout)
        return tmp_path / f"{name}.json"

    alone = compare.load_evaluation(str(evaluate("alone", "--goal-seed", "7", "--heading-hold", "0")))
    held = compare.load_evaluation(str(evaluate("held", "--goal-seed", "7", "--heading-hold", "2")))
    out = compare.compare(alone, held, legs=True)
    assert out["designs"] == {"wnwwnw": {"base": alone.means["wnwwnw"], "candidate": held.means["wnwwnw"]}}
    assert out["sets"]["train"]["designs"] == 2 and "transfer" not in out["sets"]
    assert out["sets"]["train"]["diff"] == pytest.approx(np.mean([held.means[n] - alone.means[n]
                                                                  for n in ("wnwwnw", "lnllnl")]))
    assert sorted(out["by_legs"]) == [0, 4]
    other = compare.load_evaluation(str(evaluate("other", "--goal-seed", "8", "--heading-hold", "0")))
    with pytest.raises(ValueError, match="share goal names but not their velocities"):
        compare.compare(alone, other)
