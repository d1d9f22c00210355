"""The evaluation runner in real PyBullet with scripted controllers, and its reports."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from modules_hw.design import Design
from policy import eval_report
from policy.evaluate import DesignResult, EvalSettings, evaluate_design, evaluate_designs

SETTINGS = EvalSettings(windows=2)


def _zero(design: Design):  # type: ignore[no-untyped-def]
    return lambda states, goal: np.zeros(design.num_joints)


@dataclass(frozen=True)
class ZeroFactory:
    def __call__(self, design: Design):  # type: ignore[no-untyped-def]
        return _zero(design)


def _drive_mask(design: Design) -> np.ndarray:
    joints = [j for m in design.modules for j in design.catalog[m.type].joints]
    return np.array([j.continuous for j in joints], dtype=float)


def _yaw_per_drive(design: Design) -> float:
    """Sign of the yaw rate that driving every continuous joint forward produces (measured)."""
    from sim_backend.env import ModularEnv

    with ModularEnv(design) as env:
        env.reset(seed=0)
        yaw0 = env.base_state()[5]
        for _ in range(10):
            env.step(0.4 * _drive_mask(design))
        return float(np.sign(env.base_state()[5] - yaw0))


def test_standing_still_scores_zero_on_every_goal() -> None:
    d = Design.from_name("wnwwnw")
    r = evaluate_design(d, _zero(d), SETTINGS)
    assert len(r.per_goal) == 6
    assert np.all(np.abs(r.per_goal) < 0.02)
    assert r.flipped == 0


def test_turning_controller_scores_on_yaw_goals_only() -> None:
    d = Design.from_name("wnwwnw")
    sign = _yaw_per_drive(d)
    assert sign != 0
    mask = _drive_mask(d)

    def turn(states: list[np.ndarray], goal: np.ndarray) -> np.ndarray:
        return sign * np.sign(goal[2]) * 0.5 * mask

    r = evaluate_design(d, turn, SETTINGS)
    per = dict(zip(["+x", "+y", "+yaw", "-x", "-y", "-yaw"], r.per_goal, strict=True))
    assert per["+yaw"] > 0.2 and per["-yaw"] > 0.2
    # on x / y goals it does nothing (goal wz = 0 -> zero command)
    assert abs(per["+x"]) < 0.05 and abs(per["-y"]) < 0.05
    # the same controller with its sign flipped turns the wrong way: negative
    wrong = evaluate_design(d, lambda s, g: -turn(s, g), SETTINGS)
    assert wrong.per_goal[2] < 0 and wrong.per_goal[5] < 0


def test_per_window_results_show_when_in_a_run_a_controller_tracks() -> None:
    d = Design.from_name("wnwwnw")
    sign, mask = _yaw_per_drive(d), _drive_mask(d)
    seen = {"goal": None, "steps": 0}

    def turn_then_stop(states: list[np.ndarray], goal: np.ndarray) -> np.ndarray:
        # turns toward the goal for the first window of each test run, then stands still
        if seen["goal"] is None or not np.array_equal(seen["goal"], goal):
            seen["goal"], seen["steps"] = goal, 0
        seen["steps"] += 1
        return sign * np.sign(goal[2]) * 0.5 * mask * (seen["steps"] <= 10)

    r = evaluate_design(d, turn_then_stop, EvalSettings(windows=3))
    assert len(r.per_window) == 3
    assert r.per_window[0] > 0.05 and abs(r.per_window[2]) < 0.02  # stopped: V of standing still, 0
    assert np.mean(r.per_window) == pytest.approx(r.mean)  # the same windows, averaged the other way
    js = eval_report.to_json([r])
    assert js["designs"]["wnwwnw"]["per_window"] == list(r.per_window)
    assert js["means_by_window"] == {"train": list(r.per_window), "all": list(r.per_window)}
    assert "| train | " + " | ".join(f"{v:.3f}" for v in r.per_window) + " |" in eval_report.to_markdown([r])
    # results read back from a CSV have no windows, and the reports leave them out
    back = eval_report.from_csv(eval_report.to_csv([r]))
    assert back[0].per_window == () and "means_by_window" not in eval_report.to_json(back)
    assert "window 1" not in eval_report.to_markdown(back)


def _turning_car() -> Callable[..., tuple[float, ...]]:
    """Per-goal scores of the car turning the goal's way at half speed, one window, under EvalSettings(**kw)."""
    d = Design.from_name("wnwwnw")
    sign, mask = _yaw_per_drive(d), _drive_mask(d)

    def turn(states: list[np.ndarray], goal: np.ndarray) -> np.ndarray:
        return sign * np.sign(goal[2]) * 0.5 * mask

    return lambda **kw: evaluate_design(d, turn, EvalSettings(windows=1, **kw)).per_goal


def test_start_noise_makes_the_seed_matter_and_without_it_runs_are_identical() -> None:
    run = _turning_car()
    assert run(seed=0) == run(seed=7)  # the paper's test: one settled rest pose, deterministic
    noisy = run(start_noise=True, seed=0)
    assert noisy == run(start_noise=True, seed=0)
    assert noisy != run(start_noise=True, seed=7) and noisy != run(seed=0)
    assert noisy[2] > 0.1 and noisy[5] > 0.1  # still turns the right way from a perturbed pose


def test_gain_jitter_runs_each_goal_on_other_actuators_seeded() -> None:
    run = _turning_car()
    np.testing.assert_array_equal(EvalSettings().gains(3, 8), np.ones(8))
    g = EvalSettings(gain_jitter=0.25).gains(0, 8)
    assert g.min() >= 0.75 and g.max() <= 1.25 and not np.allclose(g, 1)
    assert not np.array_equal(g, EvalSettings(gain_jitter=0.25).gains(1, 8))  # each goal its own actuators
    nominal, jittered = run(), run(gain_jitter=0.25)
    assert jittered == run(gain_jitter=0.25) and jittered != run(gain_jitter=0.25, seed=7)
    assert jittered != nominal
    assert jittered[2] > 0.1 and jittered[5] > 0.1  # still turns the right way on mismatched drives


def test_workers_give_the_same_results_and_reports(tmp_path: Path) -> None:
    names = ["wnwwnw", "wnwwnl"]
    serial = evaluate_designs(names, ZeroFactory(), SETTINGS, workers=1, progress=False)
    parallel = evaluate_designs(names, ZeroFactory(), SETTINGS, workers=2, progress=False)
    assert [r.design for r in parallel] == names
    np.testing.assert_allclose([r.per_goal for r in serial], [r.per_goal for r in parallel], atol=1e-9)
    paths = eval_report.write_all(serial, tmp_path)
    assert paths["png"].read_bytes()[:4] == b"\x89PNG"
    assert "| train | 1 |" in paths["md"].read_text() and "| transfer | 1 |" in paths["md"].read_text()
    rows = paths["csv"].read_text().splitlines()
    assert rows[0].startswith("design,set,mean,+x") and len(rows) == 3
    back = eval_report.from_csv(paths["csv"].read_text())
    assert [r.design for r in back] == names and [r.flipped for r in back] == [r.flipped for r in serial]
    np.testing.assert_allclose([r.per_goal for r in back], [r.per_goal for r in serial], atol=5e-5)


def test_compare_reads_saved_evaluations_and_rejects_bad_ones(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = [DesignResult("llllll", (0.5,) * 6, 0), DesignResult("lllllw", (0.2, -0.1, 0.3, 0.3, 0.3, 0.3), 1),
         DesignResult("wlllll", (0.1,) * 6, 0)]
    b = [DesignResult("llllll", (0.3,) * 6, 2), DesignResult("wnwwnw", (0.8,) * 6, 0)]
    (tmp_path / "a.csv").write_text(eval_report.to_csv(a))
    (tmp_path / "b.csv").write_text(eval_report.to_csv(b))
    png = tmp_path / "cmp.png"
    assert eval_report.main([f"gnn={tmp_path / 'a.csv'}", f"mlp={tmp_path / 'b.csv'}", "--png", str(png)]) == 0
    rows = {line.split(" | ")[0].strip("| "): line for line in capsys.readouterr().out.splitlines()}
    assert rows["gnn"].startswith("| gnn | 0.500 | 0.158 | 2 of 2 | 0.100 | 0.500 |") and rows["gnn"].endswith("| 1 |")
    assert rows["mlp"].startswith("| mlp | 0.550 |  |  |  | 0.300 | 0.800 | 2 |")
    assert png.read_bytes()[:4] == b"\x89PNG"
    bad = tmp_path / "bad.csv"
    bad.write_text(eval_report.to_csv(a).replace("0.1000", "nan", 1))
    with pytest.raises(SystemExit):
        eval_report.main([f"x={bad}"])
    assert "non-finite metric for" in capsys.readouterr().err
    bad.write_text("design,mean\nllllll,0.5\n")
    with pytest.raises(ValueError, match="not an evaluation CSV"):
        eval_report.from_csv(bad.read_text(), "bad.csv")


def test_set_means_split_training_and_transfer() -> None:
    results = [DesignResult("llllll", (0.5,) * 6, 0), DesignResult("wnwwnw", (0.7,) * 6, 0),
               DesignResult("lllllw", (0.1,) * 6, 1)]
    means = eval_report.set_means(results)
    assert means["train"] == pytest.approx(0.6)
    assert means["transfer"] == pytest.approx(0.1)
    js = eval_report.to_json(results)
    assert js["min_transfer"] == pytest.approx(0.1)
    json.dumps(js)


def test_eval_command_prints_json_and_writes_reports(tmp_path: Path) -> None:
    import subprocess
    import sys

    from policy.checkpoint import fresh_policy_checkpoint

    ckpt = fresh_policy_checkpoint(tmp_path / "policy")
    out = tmp_path / "eval"
    proc = subprocess.run(
        [sys.executable, "-m", "robotd.cli", "eval", "--policy", str(ckpt), "--designs", "wnwwnw,lllllw",
         "--windows", "1", "--workers", "1", "--out", str(out), "--json", "--quiet"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    js = json.loads(proc.stdout)
    assert set(js["designs"]) == {"wnwwnw", "lllllw"}
    assert set(js["means"]) == {"train", "transfer", "all"}
    assert all(len(v["per_goal"]) == 6 for v in js["designs"].values())
    assert (out / "eval.png").exists() and (out / "eval.csv").exists()
    bad = subprocess.run([sys.executable, "-m", "robotd.cli", "eval", "--policy", str(tmp_path / "nope")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "manifest.json is missing" in bad.stderr
    seed = subprocess.run([sys.executable, "-m", "robotd.cli", "eval", "--policy", str(ckpt), "--seed", "3"],
                          capture_output=True, text=True, timeout=60)
    assert seed.returncode == 2 and "--seed changes nothing without --start-noise or --gain-jitter" in seed.stderr
    jitter = subprocess.run([sys.executable, "-m", "robotd.cli", "eval", "--policy", str(ckpt), "--gain-jitter", "1"],
                            capture_output=True, text=True, timeout=60)
    assert jitter.returncode == 2 and "--gain-jitter must lie in [0, 1), got 1.0" in jitter.stderr
    hold = subprocess.run([sys.executable, "-m", "robotd.cli", "eval", "--policy", str(ckpt), "--heading-hold",
                           "-1"], capture_output=True, text=True, timeout=60)
    assert hold.returncode == 2 and "--heading-hold must be a gain >= 0 [1/s] (0: off), got -1.0" in hold.stderr
    soft = subprocess.run([sys.executable, "-m", "robotd.cli", "eval", "--policy", str(ckpt), "--contact-stiffness",
                           "-5"], capture_output=True, text=True, timeout=60)
    assert soft.returncode == 2 and "--contact-stiffness: contact_stiffness -5.0: give a positive" in soft.stderr


def test_eval_runs_in_the_world_the_policy_was_trained_in_unless_told(tmp_path: Path) -> None:
    from test_demo import _soft_policy

    ckpt = _soft_policy(tmp_path / "policy")

    def run(*extra: str) -> tuple[str, list[float]]:
        proc = subprocess.run([sys.executable, "-m", "robotd.cli", "eval", "--policy", str(ckpt), "--designs",
                               "wwwwww", "--windows", "1", "--workers", "1", "--out", str(tmp_path / "eval"),
                               "--json", "--quiet", *extra], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        return proc.stderr, json.loads(proc.stdout)["designs"]["wwwwww"]["per_goal"]

    trained, per_goal = run()
    assert "evaluating with soft contacts (30000 N/m, 300 N s/m) (the world the policy was trained in)" in trained
    assert run("--contact-stiffness", "30000")[1] == per_goal
    rigid, rigid_goal = run("--contact-stiffness", "0")
    assert "evaluating with rigid contacts" in rigid and rigid_goal != per_goal


def test_soft_contacts_give_a_six_wheeler_the_load_that_rigid_ones_leave_to_the_solver() -> None:
    """EvalSettings.sim is the world the runs happen in: one wheel driven alone spins the body only with
    PyBullet's rigid contacts, which put 52.6 N on that wheel (rear-left) and 2.2 N on its mirror twin."""
    from sim_backend.env import SimConfig

    d = Design.from_name("wwwwww")
    u = np.zeros(d.num_joints)
    u[d.joint_names().index("p3.drive")] = 1.0
    rigid = evaluate_design(d, lambda states, goal: u, EvalSettings(windows=2)).per_goal
    soft = evaluate_design(d, lambda states, goal: u, EvalSettings(windows=2, sim=SimConfig(contact_stiffness=3e4)))
    assert rigid[5] > 0.4 and rigid[2] < -0.4  # it turns clockwise: right for -yaw, wrong for +yaw (measured 0.57, -0.87)
    assert max(abs(v) for v in soft.per_goal) < 0.05  # the five braked wheels hold it (measured 0.0)


def test_shipped_policy_is_complete_and_runs() -> None:
    """The committed checkpoint: small, trained on the 12 designs, its evaluation and provenance recorded."""
    from modules_hw.catalog import DEFAULT_CATALOG
    from modules_hw.design import training_designs
    from policy import layouts
    from policy.runtime import PolicyRunner

    root = Path(__file__).resolve().parents[1] / "robotd" / "assets" / "policy"
    size = sum(p.stat().st_size for p in root.iterdir())
    assert size < 20e6
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["kind"] == "policy" and manifest["arch"] == "gnn" and manifest["trained"] is True
    assert manifest["designs"] == training_designs()
    assert manifest["goal_limits"] == {"max_speed": 0.314, "max_yaw_rate": 1.1}
    assert len(manifest["git_commit"]) == 40 and manifest["train_config"]["iterations"] >= 1
    ev = manifest["evaluation"]
    assert set(training_designs()) <= set(ev["designs"]) and "train" in ev["means"]
    in_dims = layouts.policy_in_dims(DEFAULT_CATALOG)
    for name in ("llllll", "wnwwnw", "lllllw"):
        design = Design.from_name(name)
        runner = PolicyRunner.from_checkpoint(root, design)
        outs = runner.act([np.zeros(in_dims[m.type]) for m in design.modules])
        assert all(np.isfinite(o).all() for o in outs)
