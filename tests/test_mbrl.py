"""The MBRL loop end to end at tiny sizes: interrupted, resumed, finished, loadable checkpoint."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from modules_hw.design import Design
from policy.bc import bc_pairs
from policy.goals import TEST_GOAL_NAMES
from policy.mbrl import run_from_config
from policy.mbrl_config import (
    BCConfig,
    DaggerConfig,
    MBRLConfig,
    SimSection,
    TrainConfigError,
    config_to_dict,
    load_config,
)
from policy.runtime import PolicyRunner
from policy.trajdata import TrajData, load_trajdata
from sim_backend.rollouts import load_rollouts

TINY = """
designs = ["wnwwnw", "lnllnl"]
iterations = 2
threads = 1

[collect]
rollouts_per_joint = 1
steps = 30
workers = 1

[model]
hidden = 32
internal = 24
message = 8
lstm_hidden = 12
first_steps = 40
refit_steps = 10
batch_per_design = 16
max_seq_len = 3
seq_len_every = 10
designs_every = 10
val_windows = 20

[trajopt]
runs_per_design = 3
replans = 2
iters_first = 2
iters_after = 1
workers = 2

[bc]
hidden = 32
internal = 24
message = 8
lstm_hidden = 12
steps = 20
batch_per_design = 16

[eval]
designs = "wnwwnw"
final_designs = "wnwwnw,lnllnl"
windows = 1
workers = 1
"""


def _train(config: Path, run: Path, *extra: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "robotd.cli", "train", "--config", str(config), "--run", str(run), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )


@pytest.mark.slow
def test_tiny_run_resumes_after_a_kill_extends_and_ships_a_loadable_policy(tmp_path: Path) -> None:
    config, run = tmp_path / "tiny.toml", tmp_path / "run"
    config.write_text(TINY.replace("iterations = 2", "iterations = 1"))
    first = _train(config, run)
    marker = run / "stages" / "model_1.json"
    deadline = time.monotonic() + 120
    while not marker.exists() and first.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert marker.exists(), "the model stage never finished"
    first.send_signal(signal.SIGKILL)  # hard interruption in the middle of trajopt_1
    first.wait()
    model_stamp = (run / "iter1" / "model" / "weights.pt").stat().st_mtime_ns
    assert not (run / "stages" / "final.json").exists()

    second = _train(config, run, "--threads", "2")  # a resume may use more (or fewer) threads
    out, _ = second.communicate(timeout=240)
    assert second.returncode == 0, out
    log = (run / "train.log").read_text()
    assert "stage collect: already finished, skipped" in log
    assert "stage model_1: already finished, skipped" in log
    assert "from iteration 1 on: threads 1 -> 2" in log
    assert json.loads((run / "config.json").read_text())["threads"] == 2
    assert (run / "iter1" / "model" / "weights.pt").stat().st_mtime_ns == model_stamp
    first_final = json.loads((run / "stages" / "final.json").read_text())
    assert first_final["summary"]["best_iteration"] == 1 and not (run / "stages" / "model_2.json").exists()

    # the finished run goes on for a second iteration when its config asks for one more, here with
    # the beta-NLL loss for the refit, periodic and gait rollouts beside the splines, DAgger labels of the
    # first policy's states and a cloning on both iterations' MPC runs (settings an extension may change),
    # written as a config on top of the first one (base = ...)
    more = tmp_path / "more.toml"
    more.write_text('base = "tiny.toml"\niterations = 2\n\n[collect]\nperiodic_per_joint = 1\ngait_per_joint = 1\n'
                    "\n[model]\nnll_beta = 1.0\n\n[bc]\ndata_iterations = 2\n\n[dagger]\nruns_per_design = 2\n")
    assert not (run / "data" / "periodic").exists() and not (run / "data" / "gait").exists()
    third = _train(more, run)
    out, _ = third.communicate(timeout=240)
    assert third.returncode == 0, out
    # the run directory keeps the merged config as one file that needs no base
    kept = (run / "config.toml").read_text()
    assert "base =" not in kept and "resolved" in kept and "more.toml" in kept
    assert load_config(run / "config.toml") == load_config(more)
    log = (run / "train.log").read_text()
    assert "extending the run from 1 to 2 iterations" in log
    assert ("from iteration 2 on: bc.data_iterations 1 -> 2, collect.gait_per_joint 0 -> 1, "
            "collect.periodic_per_joint 0 -> 1, dagger.runs_per_design 0 -> 2, model.nll_beta 0.0 -> 1.0") in log
    assert "from iteration 2 on: threads 2 -> 1" in log  # back to the config's own
    changes = json.loads((run / "config_changes.json").read_text())
    assert changes[0] == {"from_iteration": 1, "changes": {"threads": [1, 2]}}
    assert changes[-1] == {"from_iteration": 2, "changes": {"threads": [2, 1]}}
    assert changes[1:-1] == [{"from_iteration": 2, "changes": {"bc.data_iterations": [1, 2],
                                                         "collect.gait_per_joint": [0, 1],
                                                         "collect.periodic_per_joint": [0, 1],
                                                         "dagger.runs_per_design": [0, 2],
                                                         "model.nll_beta": [0.0, 1.0]}}]
    periodic = {n: load_rollouts(run / "data" / "periodic" / f"{n}.npz") for n in ("wnwwnw", "lnllnl")}
    assert {n: (len(r), r.meta["actions"]) for n, r in periodic.items()} == {"wnwwnw": (8, "periodic"),
                                                                            "lnllnl": (12, "periodic")}
    # gaits only where there are legs: lnllnl, not wnwwnw
    assert sorted(p.name for p in (run / "data" / "gait").iterdir()) == ["lnllnl.npz"]
    assert load_rollouts(run / "data" / "gait" / "lnllnl.npz").meta["actions"] == "gait"
    model_2 = json.loads((run / "stages" / "model_2.json").read_text())["summary"]
    model_1 = json.loads((run / "stages" / "model_1.json").read_text())["summary"]
    # the refit trains on the splines, the first iteration's MPC runs and now the 20 periodic and 12 gait rollouts
    assert model_2["model_train_episodes"] == model_1["model_train_episodes"] + 3 * 2 + 20 + 12
    trained = lambda i: json.loads((run / f"iter{i}" / "model" / "manifest.json").read_text())["train"]  # noqa: E731
    assert trained(1)["nll_beta"] == 0.0 and trained(2)["nll_beta"] == 1.0
    # DAgger (from iteration 2 on): the first policy drove both designs twice, the teacher labelled every
    # second state on the second model
    assert not (run / "stages" / "dagger_1.json").exists() and (run / "stages" / "dagger_2.json").exists()
    from policy.dagger import dagger_pairs, load_dagger

    labelled = {n: load_dagger(run / "iter2" / "dagger" / f"{n}.npz") for n in ("wnwwnw", "lnllnl")}
    assert all(d.states.shape[0] == 2 and d.labelled.sum() > 0 for d in labelled.values())
    dagger_2 = json.loads((run / "stages" / "dagger_2.json").read_text())["summary"]
    assert dagger_2["dagger_labels"] == sum(int(d.labelled.sum()) for d in labelled.values())
    metrics = list(csv.DictReader((run / "metrics.csv").open()))
    assert metrics[0]["dagger_labels"] == "" and int(metrics[1]["dagger_labels"]) == dagger_2["dagger_labels"]
    # the second cloning took the MPC runs of both iterations and the DAgger labels (4 copies), the first its own
    bc_1, bc_2 = (json.loads((run / "stages" / f"bc_{i}.json").read_text())["summary"] for i in (1, 2))
    def trained_pairs(its: tuple[int, ...], repeat: int = 0) -> int:  # all valid pairs less the 10% held out
        sizes = [len(bc_pairs(TrajData.concat([load_trajdata(run / f"iter{i}" / "trajopt" / f"{n}.npz")
                                               for i in its]), BCConfig()))
                 + repeat * len(dagger_pairs(labelled[n], BCConfig())) for n in ("wnwwnw", "lnllnl")]
        return sum(k - int(k * 0.1) for k in sizes)

    assert (bc_1["pairs"], bc_2["pairs"]) == (trained_pairs((1,)), trained_pairs((1, 2), repeat=4))
    assert bc_2["pairs"] > 1.5 * bc_1["pairs"] and bc_2["bc_first_iteration"] == 1
    cloned = lambda i: json.loads((run / f"iter{i}" / "policy" / "manifest.json").read_text())  # noqa: E731
    assert cloned(1)["cloned_iterations"] == [1] and cloned(2)["cloned_iterations"] == [1, 2]
    for stage in ("trajopt_1", "bc_1", "eval_1", "model_2", "trajopt_2", "dagger_2", "bc_2", "eval_2", "final"):
        assert (run / "stages" / f"{stage}.json").exists(), stage
    assert json.loads((run / "stages" / "final.json").read_text())["finished"] > first_final["finished"]

    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [r["iteration"] for r in rows] == ["1", "2"]
    assert {"model_val_error", "mpc_metric", "bc_val_loss", "policy_metric_train"} <= set(rows[0])
    assert (run / "metrics.png").read_bytes()[:4] == b"\x89PNG"
    timing = (run / "timing.md").read_text()
    assert "| trajopt_2 |" in timing and "| total |" in timing

    manifest = json.loads((run / "policy" / "manifest.json").read_text())
    assert manifest["kind"] == "policy" and manifest["designs"] == ["wnwwnw", "lnllnl"]
    assert set(manifest["evaluation"]["designs"]) == {"wnwwnw", "lnllnl"}
    runner = PolicyRunner.from_checkpoint(run / "policy", Design.from_name("lnllnl"))
    outs = runner.act([np.zeros(8)] + [np.zeros(6)] * 4)
    assert [o.shape for o in outs] == [(0,), (6,), (6,), (6,), (6,)]
    assert all(np.isfinite(o).all() for o in outs)

    # cloning again on the run's MPC data of both iterations, warm-started from its policy, into a new checkpoint
    from policy.bc_rerun import main as bc_rerun

    before = (run / "policy" / "weights.pt").read_bytes()
    assert bc_rerun(["--run", str(run), "--iteration", "1,2", "--steps", "5", "--init", str(run / "policy"),
                     "--out", str(tmp_path / "rerun"), "--quiet"]) == 0
    again = json.loads((tmp_path / "rerun" / "manifest.json").read_text())
    assert again["kind"] == "policy" and "warm-started from" in again["note"] and "seed" not in again["note"]
    assert again["iteration"] == 2 and again["cloned_iterations"] == [1, 2]
    # ... and fresh, into a policy of other widths, which its manifest records and the runtime builds
    assert bc_rerun(["--run", str(run), "--iteration", "2", "--steps", "3", "--hidden", "20", "--message", "6",
                     "--seed", "5", "--out", str(tmp_path / "wide"), "--quiet"]) == 0
    wide = json.loads((tmp_path / "wide" / "manifest.json").read_text())
    assert (wide["config"]["hidden"], wide["config"]["message"]) == (20, 6)
    assert wide["train_config"]["bc"]["hidden"] == 20 and wide["cloned_iterations"] == [2]
    assert wide["note"].endswith(", seed 5")
    assert wide["config"]["internal"] == again["config"]["internal"]  # the run's own where not given
    wide_runner = PolicyRunner.from_checkpoint(tmp_path / "wide", Design.from_name("wnwwnw"))
    assert all(np.isfinite(o).all() for o in wide_runner.act([np.zeros(8)] + [np.zeros(3)] * 4))
    with pytest.raises(SystemExit):
        bc_rerun(["--run", str(run), "--iteration", "2", "--steps", "3", "--hidden", "0", "--out", str(tmp_path / "bad")])
    with pytest.raises(SystemExit):
        bc_rerun(["--run", str(run), "--iteration", "1,x", "--steps", "5", "--out", str(tmp_path / "bad")])
    # DAgger: the run's policy drives, the teacher plans on iteration 2's model at the states it reached
    from policy.dagger import load_dagger, student_runs
    from policy.dagger import main as dagger

    assert dagger(["--run", str(run), "--model-iteration", "2", "--policy", str(run / "policy"), "--runs", "2",
                   "--steps", "10", "--every", "3", "--workers", "1", "--zero-seeds", "--verify", "--out",
                   str(tmp_path / "dagger")]) == 0
    labels = load_dagger(tmp_path / "dagger" / "lnllnl.npz")
    assert labels.states.shape[:2] == (2, 11) and labels.labelled.sum() >= 2
    assert np.abs(labels.labels[labels.labelled]).max() <= 1.0
    summary = json.loads((tmp_path / "dagger" / "summary.json").read_text())
    assert summary["dagger_labels"] == sum(d["labels"] for d in summary["designs"]) > 0
    assert all(-10 < d["student_metric"] <= 1 for d in summary["designs"])
    assert summary["zero_seeds"] and 0 <= summary["dagger_zero_seed_labels"] <= summary["dagger_labels"]
    # checked in PyBullet: a label is the teacher's only where its plan did better, the student's action elsewhere
    teacher = summary["dagger_teacher_labels"]
    assert summary["verify"] and 0 <= teacher <= summary["dagger_labels"]
    assert summary["dagger_zero_seed_labels"] <= teacher  # with verify, the zero-seeded plan's wins in PyBullet
    own = np.isclose(labels.labels, labels.actions, atol=1e-6).all(-1) & labels.labelled
    assert int(own.sum()) >= int(labels.labelled.sum()) - sum(d["teacher_labels"] for d in summary["designs"]
                                                              if d["design"] == "lnllnl")
    assert bc_rerun(["--run", str(run), "--iteration", "2", "--steps", "3", "--dagger", str(tmp_path / "dagger"),
                     "--dagger-repeat", "2", "--out", str(tmp_path / "dag_policy"), "--quiet"]) == 0
    assert "with the DAgger labels of" in json.loads((tmp_path / "dag_policy" / "manifest.json").read_text())["note"]
    assert bc_rerun(["--run", str(run), "--iteration", "2", "--steps", "3", "--dagger", str(tmp_path / "dagger"),
                     "--dagger-only", "--lr", "0.0004", "--out", str(tmp_path / "dag_only"), "--quiet"]) == 0
    only = json.loads((tmp_path / "dag_only" / "manifest.json").read_text())
    assert "behaviour cloning on the DAgger labels of " in only["note"] and ", lr 0.0004" in only["note"]
    assert f"{tmp_path / 'dagger'} alone (no MPC runs)" in only["note"]  # no MPC iteration named: none was cloned
    assert f"{run} iteration" not in only["note"]
    assert only["train_config"]["bc"]["lr"] == 0.0004
    with pytest.raises(SystemExit):
        dagger(["--run", str(run), "--model-iteration", "7", "--policy", str(run / "policy"), "--out",
                str(tmp_path / "bad")])
    # the search teacher: no model, the best of C perturbations of the student's own actions in PyBullet
    assert dagger(["--run", str(run), "--policy", str(run / "policy"), "--runs", "2", "--steps", "10", "--every",
                   "3", "--workers", "1", "--search", "4", "--search-std", "0.3", "--search-tail", "3",
                   "--start-noise-share", "1", "--out", str(tmp_path / "search")]) == 0
    found = load_dagger(tmp_path / "search" / "lnllnl.npz")
    searched = json.loads((tmp_path / "search" / "summary.json").read_text())
    assert searched["search"] == 4 and searched["verify"] and found.labelled.sum() >= 2
    assert searched["search_tail"] == 3 and searched["start_noise_share"] == 1
    assert not np.allclose(found.states[0, 0], found.states[1, 0])  # every run from its own perturbed start
    moved = ~np.isclose(found.labels, found.actions, atol=1e-6).all(-1) & found.labelled
    assert int(moved.sum()) == sum(d["teacher_labels"] for d in searched["designs"] if d["design"] == "lnllnl")
    # the hold teacher: the student inside a heading hold drives, and the actions it applied are the labels
    assert dagger(["--run", str(run), "--policy", str(run / "policy"), "--runs", "2", "--steps", "8", "--workers",
                   "1", "--hold-teacher", "4", "--hold-turn-cap", "0.5", "--out", str(tmp_path / "hold")]) == 0
    held = load_dagger(tmp_path / "hold" / "lnllnl.npz")
    hold_summary = json.loads((tmp_path / "hold" / "summary.json").read_text())
    assert (hold_summary["hold_teacher"], hold_summary["hold_turn_cap"], hold_summary["verify"]) == (4, 0.5, False)
    assert not held.labelled[:, 0].any() and held.labelled[:, 1:][held.upright[:, :-1]].all()
    np.testing.assert_array_equal(held.labels[held.labelled], held.actions[held.labelled])
    from policy.mbrl import CheckpointPolicy

    lnllnl = Design.from_name("lnllnl")
    alone = student_runs(lnllnl, CheckpointPolicy(run / "policy", heading_hold=0.0)(lnllnl), held.goals, 8,
                         load_config(run / "config.toml").sim.world())[1]
    assert np.abs(alone - held.actions).max() > 1e-4  # the hold was in force: the student alone acts otherwise
    for bad in (["--search", "4", "--model-iteration", "2"], ["--search", "4", "--search-std", "0"], [],
                ["--search", "4", "--start-noise-share", "2"], ["--search", "4", "--search-tail", "-1"],
                ["--hold-teacher", "4", "--search", "4"], ["--hold-teacher", "4", "--verify"],
                ["--hold-teacher", "-1"], ["--hold-turn-cap", "0.5"], ["--hold-teacher", "nan"],
                ["--search", "4", "--turn-std", "-1"]):
        with pytest.raises(SystemExit):
            dagger(["--run", str(run), "--policy", str(run / "policy"), "--out", str(tmp_path / "bad"), *bad])
    assert (run / "policy" / "weights.pt").read_bytes() == before  # the run is left alone
    rerun = PolicyRunner.from_checkpoint(tmp_path / "rerun", Design.from_name("lnllnl"))
    assert all(np.isfinite(o).all() for o in rerun.act([np.zeros(8)] + [np.zeros(6)] * 4))


def test_a_resume_may_add_iterations_and_nothing_else(tmp_path: Path) -> None:
    from policy.mbrl import check_resume

    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    stored = json.loads(json.dumps(config_to_dict(load_config(config))))
    assert check_resume(stored, stored, tmp_path) == (2, [])
    assert check_resume(stored, {**stored, "iterations": 3}, tmp_path) == (2, [])
    with pytest.raises(TrainConfigError, match="not drop them"):
        check_resume(stored, {**stored, "iterations": 1}, tmp_path)
    changed = {**stored, "bc": {**stored["bc"], "steps": 21}, "seed": 1}
    with pytest.raises(TrainConfigError, match=r"differs in: bc\.steps, seed\)"):
        check_resume(stored, changed, tmp_path)
    # an extension may change the refit settings, and nothing else
    beta = {**stored, "model": {**stored["model"], "nll_beta": 1.0, "refit_max_seconds": 900.0}}
    with pytest.raises(TrainConfigError, match=r"differs in: model\.nll_beta, model\.refit_max_seconds\)"):
        check_resume(stored, beta, tmp_path)  # not an extension
    assert check_resume(stored, {**beta, "iterations": 3}, tmp_path) == (
        2, ["model.nll_beta", "model.refit_max_seconds"])
    periodic = {**stored, "iterations": 3, "collect": {**stored["collect"], "periodic_per_joint": 4}}
    assert check_resume(stored, periodic, tmp_path) == (2, ["collect.periodic_per_joint"])
    gait = {**stored, "iterations": 3, "collect": {**stored["collect"], "gait_per_joint": 2}}
    assert check_resume(stored, gait, tmp_path) == (2, ["collect.gait_per_joint"])
    # ... and the MPC runs per design, their DDP iterations and the cloning budget of the iterations to come
    budget = {**stored, "trajopt": {**stored["trajopt"], "runs_per_design": stored["trajopt"]["runs_per_design"] + 1},
              "bc": {**stored["bc"], "steps": 40, "max_seconds": 5.0}}
    with pytest.raises(TrainConfigError, match=r"differs in: bc\.max_seconds, bc\.steps, trajopt\.runs_per_design\)"):
        check_resume(stored, budget, tmp_path)  # not an extension
    assert check_resume(stored, {**budget, "iterations": 3}, tmp_path) == (
        2, ["bc.max_seconds", "bc.steps", "trajopt.runs_per_design"])
    ddp = {**stored, "iterations": 3, "trajopt": {**stored["trajopt"], "iters_first": 24, "iters_after": 16}}
    assert check_resume(stored, ddp, tmp_path) == (2, ["trajopt.iters_after", "trajopt.iters_first"])
    student = {**stored, "iterations": 3, "trajopt": {**stored["trajopt"], "start_states": "student"}}
    assert check_resume(stored, student, tmp_path) == (2, ["trajopt.start_states"])
    with pytest.raises(TrainConfigError, match=r"differs in: trajopt\.start_states\)"):
        check_resume(stored, {**student, "iterations": 2}, tmp_path)  # not an extension
    with pytest.raises(TrainConfigError, match=r"differs in: bc\.lr\)"):
        check_resume(stored, {**budget, "iterations": 3, "bc": {**budget["bc"], "lr": 0.1}}, tmp_path)
    with pytest.raises(TrainConfigError, match=r"differs in: model\.hidden\).*only model\.nll_beta"):
        check_resume(stored, {**stored, "iterations": 3, "model": {**stored["model"], "hidden": 8}}, tmp_path)
    # the simulated world is fixed for the life of a run, extensions included
    soft = {**stored, "iterations": 3, "sim": {**stored["sim"], "contact_stiffness": 3e4}}
    with pytest.raises(TrainConfigError, match=r"differs in: sim\.contact_stiffness\)"):
        check_resume(stored, soft, tmp_path)
    # any resume may change how the work is spread over the cores, and that alone
    cores = {**stored, "threads": stored["threads"] + 1, "trajopt": {**stored["trajopt"], "workers": 3}}
    assert check_resume(stored, cores, tmp_path) == (2, ["threads", "trajopt.workers"])
    with pytest.raises(TrainConfigError, match=r"differs in: seed\).*only threads, collect\.workers"):
        check_resume(stored, {**cores, "seed": 1}, tmp_path)
    # the command refuses before touching the run directory
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(stored))
    config.write_text(TINY.replace("steps = 20", "steps = 21"))
    with pytest.raises(TrainConfigError, match=r"differs in: bc\.steps"):
        run_from_config(config, run)
    assert json.loads((run / "config.json").read_text()) == stored
    # a run started before a setting existed: the missing key counts as its default, not as a difference
    # (a run from before [sim] existed is a rigid-contact run, as a config without [sim] is)
    older = {**{k: v for k, v in stored.items() if k != "sim"}, "seed": 1,
             "bc": {k: v for k, v in stored["bc"].items() if k != "lr_final_factor"}}
    (run / "config.json").write_text(json.dumps(older))
    config.write_text(TINY)
    with pytest.raises(TrainConfigError, match=r"differs in: seed\)"):
        run_from_config(config, run)


@pytest.mark.slow
def test_a_soft_contact_run_keeps_its_world_from_the_data_to_the_shipped_checkpoint(tmp_path: Path) -> None:
    """[sim]: every stage simulates the run's world and the checkpoints record it; a fit refuses other data."""
    from policy.checkpoint import read_manifest
    from policy.data import DataError
    from policy.mbrl_config import sim_of_manifest
    from policy.mbrl_model import fit_model
    from sim_backend.env import SimConfig

    config, run = tmp_path / "soft.toml", tmp_path / "run"
    config.write_text(TINY.replace("iterations = 2", "iterations = 1") + "\n[sim]\ncontact_stiffness = 30000\n")
    proc = _train(config, run)
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out[-3000:]
    soft = SimConfig(contact_stiffness=3e4)
    data = load_rollouts(run / "data" / "random" / "wnwwnw.npz")
    assert SimConfig.from_dict(data.meta["sim"]) == soft
    assert sim_of_manifest(read_manifest(run / "iter1" / "model", kind="model")) == soft
    shipped = read_manifest(run / "policy", kind="policy")
    assert sim_of_manifest(shipped) == soft and shipped["evaluation"]["world"] == soft.describe()
    # the same run directory with rigid contacts: refused, naming the setting
    rigid = tmp_path / "rigid.toml"
    rigid.write_text(TINY)
    with pytest.raises(TrainConfigError, match=r"differs in: sim\.contact_stiffness\)"):
        run_from_config(rigid, run)
    # a rigid-contact model fit on the soft rollouts: refused, naming the file and both worlds
    with pytest.raises(DataError, match=r"wnwwnw\.npz was recorded with soft contacts \(30000 N/m.*run's \[sim\] is "
                                        r"rigid contacts"):
        fit_model(load_config(rigid), run / "data" / "random", [], None, tmp_path / "model", seed=0, progress=False)
    # the MLP baselines clone the run's MPC runs and are evaluated in its world: a rigid config is refused
    from policy import baselines

    with pytest.raises(TrainConfigError, match=r"\[sim\] soft contacts \(30000 N/m, 300 N s/m\) in .*rigid contacts here"):
        baselines.main(["--config", str(rigid), "--run", str(run), "--iteration", "1"])
    cfg = load_config(config)
    ckpt = baselines.train_baseline(cfg, run, "hc-mlp", 1, progress=False)
    manifest = read_manifest(ckpt, kind="policy")
    assert (manifest["arch"], manifest["iteration"], manifest["cloned_iterations"]) == ("hc-mlp", 1, [1])
    assert sim_of_manifest(manifest) == soft and manifest["bc"]["steps"] == cfg.bc.steps
    runner = PolicyRunner.from_checkpoint(ckpt, Design.from_name("lnllnl"))
    assert runner.manifest["designs"] == list(cfg.designs)
    means = baselines.evaluate_baseline(cfg, ckpt, "hc-mlp", "wnwwnw", progress=False)["means"]
    assert np.isfinite(means["all"]) and (ckpt.parent / "hc-mlp-eval" / "eval.csv").is_file()


def test_student_starts_drive_the_previous_iterations_policy(tmp_path: Path) -> None:
    import torch

    from modules_hw.catalog import DEFAULT_CATALOG
    from policy.checkpoint import save_checkpoint
    from policy.goals import sample_goal_velocities
    from policy.mbrl import CheckpointPolicy, Loop
    from policy.mpc import student_starts
    from policy.policy_net import build_policy
    from policy.rundir import RunDir

    config = tmp_path / "tiny.toml"
    config.write_text(TINY.replace("[trajopt]\n", "[trajopt]\nstart_states = \"student\"\n"))
    cfg = load_config(config)
    loop = Loop(cfg, RunDir(tmp_path / "run"), progress=False)
    torch.manual_seed(0)
    save_checkpoint(loop.policy_path(1), build_policy(DEFAULT_CATALOG, cfg.bc.gnn()), loop.policy_manifest(1))
    goals = sample_goal_velocities(np.random.default_rng(1), cfg.trajopt.runs_per_design)
    assert loop._starts(1, "wnwwnw", np.random.default_rng(0), goals) is None  # iteration 1: all from rest
    starts = loop._starts(2, "wnwwnw", np.random.default_rng(0), goals)
    assert starts is not None and starts.shape[0] == 3
    assert np.isfinite(starts[:2]).all() and np.isnan(starts[2]).all()  # round(0.5 x 3) = 2 resampled, 1 from rest
    d = Design.from_name("wnwwnw")
    steps = cfg.trajopt.replans * cfg.trajopt.execute
    expected = student_starts(d, CheckpointPolicy(loop.policy_path(1))(d), goals[:2], steps,
                              np.random.default_rng(0), cfg.trajopt.start_joint_noise)
    np.testing.assert_array_equal(starts[:2], expected)


def test_dagger_turned_on_by_an_extension_relabels_only_iterations_not_cloned_yet(tmp_path: Path) -> None:
    from policy.mbrl import Loop
    from policy.rundir import RunDir

    config = tmp_path / "tiny.toml"
    config.write_text(TINY + "\n[dagger]\nruns_per_design = 2\n")
    run = RunDir(tmp_path / "run")
    for stage in ("model_2", "trajopt_2", "bc_2", "eval_2", "model_3", "trajopt_3"):
        run.run_stage(stage, dict)  # iteration 2 finished without DAgger, iteration 3 before its cloning
    cfg = load_config(config)
    assert [Loop(cfg, run, progress=False).runs_dagger(i) for i in (1, 2, 3, 4)] == [False, False, True, True]
    off = Loop(replace(cfg, dagger=DaggerConfig()), run, progress=False)
    assert not any(off.runs_dagger(i) for i in (1, 2, 3, 4))


def test_keep_best_keeps_the_best_policy_so_far_when_the_cloning_scores_lower(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    import policy.mbrl as mbrl
    from modules_hw.catalog import DEFAULT_CATALOG
    from policy.checkpoint import load_checkpoint, make_manifest, save_checkpoint
    from policy.evaluate import DesignResult
    from policy.policy_net import build_policy
    from policy.rundir import RunDir

    cfg = load_config(_write(tmp_path / "tiny.toml", TINY))
    nets = {}
    for k, name in enumerate(("init", "run/iter1/policy", "run/iter2/policy", "run/iter3/policy")):
        torch.manual_seed(k)
        nets[name] = build_policy(DEFAULT_CATALOG, cfg.bc.gnn())
        save_checkpoint(tmp_path / name, nets[name], make_manifest("policy", "gnn", DEFAULT_CATALOG, cfg.bc.gnn(),
                                                                   dt=1 / 12, trained=True, note=name))
    # the evaluation's figures, by checkpoint (a moved cloning keeps its figure)
    scores = {"init": 0.625, "run/iter1/policy": 0.375, "run/iter2/policy": 0.5, "run/iter2/policy_cloned": 0.5,
              "run/iter3/policy": 0.75}
    evaluated = []

    def fake_evaluate(path: Path, names: list[str], *_: object) -> list[DesignResult]:
        evaluated.append(str(path.relative_to(tmp_path)))
        return [DesignResult(n, (scores[evaluated[-1]],) * 6, 0) for n in names]

    monkeypatch.setattr(mbrl, "_evaluate", fake_evaluate)
    with_init = replace(cfg, init_policy=str(tmp_path / "init"))
    run = RunDir(tmp_path / "run")
    # off (the paper's): iteration 1's cloning is its policy although the init policy is better
    plain = mbrl.Loop(with_init, run, progress=False)
    assert run.run_stage("eval_1", lambda: plain.evaluate(1)) == {"policy_metric_train": 0.375,
                                                                    "policy_metric_all": 0.375}
    # turned on from iteration 2: the init policy is evaluated once (stage eval_0) and beats both iteration 1's
    # policy and iteration 2's cloning, so iteration 2's policy is a copy of it and the cloning is moved aside
    loop = mbrl.Loop(replace(with_init, bc=replace(cfg.bc, keep_best=True)), run, progress=False)
    assert run.run_stage("eval_0", loop.evaluate_init) == {"policy_metric_train": 0.625, "policy_metric_all": 0.625}
    evaluated.clear()
    second = run.run_stage("eval_2", lambda: loop.evaluate(2))
    assert evaluated == ["run/iter2/policy"]  # the init policy's figure is eval_0's, iteration 1's eval_1's
    assert second == {"policy_metric_train": 0.625, "policy_metric_all": 0.625, "kept_best": 1, "kept_iteration": 0,
                      "cloned_metric_train": 0.5, "cloned_metric_all": 0.5}
    kept, manifest = load_checkpoint(loop.policy_path(2), kind="policy")
    assert manifest["note"] == "init" and manifest["kept"]["from"] == str(tmp_path / "init")
    for a, b in zip(kept.parameters(), nets["init"].parameters(), strict=True):
        assert torch.equal(a, b)
    assert load_checkpoint(loop.cloned_path(2), kind="policy")[1]["note"] == "run/iter2/policy"
    # a rerun of the stage (interrupted after the move) evaluates the cloning where it was moved
    assert loop.evaluate(2) == second and evaluated[-1] == "run/iter2/policy_cloned"
    assert load_checkpoint(loop.policy_path(2), kind="policy")[1]["note"] == "init"
    # iteration 3's cloning beats the best before it (0.625, the init policy and its copy): it stays
    third = run.run_stage("eval_3", lambda: loop.evaluate(3))
    assert third["kept_best"] == 0 and third["policy_metric_all"] == 0.75 and "kept_iteration" not in third
    assert not loop.cloned_path(3).exists()
    assert load_checkpoint(loop.policy_path(3), kind="policy")[1]["note"] == "run/iter3/policy"
    rows = list(csv.DictReader((tmp_path / "run" / "metrics.csv").open()))
    assert [(r["policy_metric_all"], r.get("kept_best"), r.get("cloned_metric_all")) for r in rows] == [
        ("0.375", "", ""), ("0.625", "1", "0.5"), ("0.75", "0", "0.75")]
    assert mbrl.best_iteration(run, 3) == 3
    # without an init policy iteration 1 has nothing to compare with
    assert mbrl.Loop(replace(loop.cfg, init_policy=""), RunDir(tmp_path / "other"), progress=False).best_before(1) \
        is None


def _init_and_first_cloning(tmp_path: Path, cfg: MBRLConfig) -> None:
    """Two different untrained policies: ``tmp_path/init`` and iteration 1's cloning of ``tmp_path/run``."""
    import torch

    from modules_hw.catalog import DEFAULT_CATALOG
    from policy.checkpoint import make_manifest, save_checkpoint
    from policy.policy_net import build_policy

    for k, name in enumerate(("init", "run/iter1/policy")):
        torch.manual_seed(k)
        save_checkpoint(tmp_path / name, build_policy(DEFAULT_CATALOG, cfg.bc.gnn()),
                        make_manifest("policy", "gnn", DEFAULT_CATALOG, cfg.bc.gnn(), dt=1 / 12, trained=True,
                                      note=name))


def test_keep_best_with_start_noise_seeds_compares_the_mean_over_every_start_set(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import policy.mbrl as mbrl
    from policy.evaluate import DesignResult
    from policy.rundir import RunDir

    cfg = load_config(_write(tmp_path / "tiny.toml", TINY + "start_noise_seeds = 2\n"))  # TINY ends in [eval]
    assert cfg.eval.start_noise_seeds == 2
    _init_and_first_cloning(tmp_path, cfg)
    # from rest the init policy is ahead (0.65 against 0.62); from perturbed starts the cloning is (0.6 / 0.5)
    scores = {("init", None): 0.65, ("init", 0): 0.5, ("init", 6): 0.5,
              ("run/iter1/policy", None): 0.62, ("run/iter1/policy", 0): 0.58, ("run/iter1/policy", 6): 0.62}
    seen = []

    def fake_evaluate(path: Path, names: list[str], *_: object, start_seed: int | None = None) -> list[DesignResult]:
        seen.append((str(path.relative_to(tmp_path)), start_seed))
        return [DesignResult(n, (scores[seen[-1]],) * 6, 0) for n in names]

    monkeypatch.setattr(mbrl, "_evaluate", fake_evaluate)
    run = RunDir(tmp_path / "run")
    loop = mbrl.Loop(replace(cfg, init_policy=str(tmp_path / "init"), bc=replace(cfg.bc, keep_best=True)), run,
                     progress=False)
    init = run.run_stage("eval_0", loop.evaluate_init)
    assert [s for _, s in seen] == [None, 0, 6]  # from rest, then two start draws that share no start
    assert init["policy_metric_all"] == 0.65 and init["policy_noise_metric_all"] == pytest.approx(0.5)
    assert init["policy_select_all"] == pytest.approx((0.65 + 0.5 + 0.5) / 3)
    first = run.run_stage("eval_1", lambda: loop.evaluate(1))
    assert first["kept_best"] == 0 and first["policy_metric_all"] == 0.62  # the cloning stays
    assert first["policy_select_all"] == pytest.approx((0.62 + 0.58 + 0.62) / 3)
    assert first["cloned_select_all"] == first["policy_select_all"] and not loop.cloned_path(1).exists()
    assert mbrl.best_iteration(run, 1) == 1
    # the from-rest figure alone would have kept the init policy
    assert mbrl.selection_figure({"policy_metric_all": 0.62}) < mbrl.selection_figure({"policy_metric_all": 0.65})
    row = next(csv.DictReader((tmp_path / "run" / "metrics.csv").open()))
    assert float(row["policy_noise_metric_all"]) == pytest.approx(0.6) and row["kept_best"] == "0"


def test_keep_best_with_validation_goals_chooses_on_them_not_on_the_test_goals(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import policy.mbrl as mbrl
    from policy.evaluate import DesignResult
    from policy.rundir import RunDir

    cfg = load_config(_write(tmp_path / "tiny.toml", TINY + "start_noise_seeds = 2\nvalidation_goals = 5\n"))
    assert cfg.eval.validation_goals == 5
    _init_and_first_cloning(tmp_path, cfg)
    # on the test goals the init policy is ahead (0.7 against 0.6); on the validation goals the cloning is
    scores = {("init", None, 0): 0.7, ("init", None, 5): 0.5, ("init", 0, 5): 0.4, ("init", 5, 5): 0.4,
              ("run/iter1/policy", None, 0): 0.6, ("run/iter1/policy", None, 5): 0.55,
              ("run/iter1/policy", 0, 5): 0.45, ("run/iter1/policy", 5, 5): 0.5}
    seen = []

    def fake_evaluate(path: Path, names: list[str], *_: object, start_seed: int | None = None,
                      validation_goals: int = 0) -> list[DesignResult]:
        seen.append((str(path.relative_to(tmp_path)), start_seed, validation_goals))
        goals = tuple(f"v{k + 1}" for k in range(validation_goals)) if validation_goals else TEST_GOAL_NAMES
        return [DesignResult(n, (scores[seen[-1]],) * len(goals), 0, goals=goals) for n in names]

    monkeypatch.setattr(mbrl, "_evaluate", fake_evaluate)
    run = RunDir(tmp_path / "run")
    loop = mbrl.Loop(replace(cfg, init_policy=str(tmp_path / "init"), bc=replace(cfg.bc, keep_best=True)), run,
                     progress=False)
    init = run.run_stage("eval_0", loop.evaluate_init)
    # the test goals from rest (reported), then the validation goals from rest and from two start draws
    # five seeds apart, so that no start is drawn twice over the five goals
    assert [(s, g) for _, s, g in seen] == [(None, 0), (None, 5), (0, 5), (5, 5)]
    assert init["policy_metric_all"] == pytest.approx(0.7) and init["policy_val_metric_all"] == pytest.approx(0.5)
    assert init["policy_val_noise_metric_all"] == pytest.approx(0.4)
    assert init["policy_select_all"] == pytest.approx((0.5 + 0.4 + 0.4) / 3) and "policy_noise_metric_all" not in init
    first = run.run_stage("eval_1", lambda: loop.evaluate(1))
    assert first["kept_best"] == 0  # lower on the test goals, yet it stays
    assert first["policy_metric_all"] == pytest.approx(0.6)
    assert first["policy_select_all"] == pytest.approx(0.5)
    assert mbrl.best_iteration(run, 1) == 1
    row = next(csv.DictReader((tmp_path / "run" / "metrics.csv").open()))
    assert float(row["policy_val_metric_all"]) == pytest.approx(0.55) and row["kept_best"] == "0"


def test_an_extensions_changes_apply_from_the_first_stage_they_govern_not_run_yet(tmp_path: Path) -> None:
    from policy.mbrl import changes_by_first_iteration
    from policy.rundir import RunDir

    run = RunDir(tmp_path / "run")
    for stage in ("model_1", "trajopt_1", "bc_1", "eval_1", "model_2", "trajopt_2", "dagger_2", "bc_2"):
        run.run_stage(stage, dict)  # stopped in iteration 2's evaluation
    keys = ["model.refit_steps", "collect.gait_per_joint", "trajopt.runs_per_design", "bc.steps",
            "dagger.runs_per_design", "bc.keep_best"]
    assert changes_by_first_iteration(run, keys, 4, 2) == {2: ["bc.keep_best"], 3: keys[:-1]}
    run.run_stage("eval_2", dict)
    assert changes_by_first_iteration(run, keys, 4, 2) == {3: keys}
    assert changes_by_first_iteration(run, keys, 2, 2) == {3: keys}  # a finished run: its next iteration


@pytest.mark.slow
def test_a_run_goes_on_from_an_init_policy(tmp_path: Path) -> None:
    import torch

    from modules_hw.catalog import DEFAULT_CATALOG
    from policy.checkpoint import load_checkpoint, make_manifest, save_checkpoint
    from policy.dagger import load_dagger
    from policy.policy_net import build_policy

    cfg = load_config(_write(tmp_path / "tiny.toml", TINY))
    torch.manual_seed(123)
    init = build_policy(DEFAULT_CATALOG, cfg.bc.gnn())
    save_checkpoint(tmp_path / "init", init, make_manifest("policy", "gnn", DEFAULT_CATALOG, cfg.bc.gnn(),
                                                           dt=1 / 12, trained=True))
    # the init policy, relative to the config file, drives 2 runs per design for the model, seeds and starts
    # iteration 1's MPC, is relabelled by DAgger and warm-starts the cloning
    config = _write(tmp_path / "from.toml", TINY.replace("iterations = 2", 'iterations = 1\ninit_policy = "init"')
                    .replace("workers = 1\n", "workers = 1\npolicy_runs_per_design = 2\n", 1)
                    .replace("[trajopt]\n", '[trajopt]\nstart_states = "student"\n')
                    .replace("[bc]\n", "[bc]\nkeep_best = true\n")
                    + "start_noise_seeds = 1\n\n[dagger]\nruns_per_design = 2\n")  # TINY ends in [eval]
    run = tmp_path / "run"
    assert run_from_config(config, run) == 0
    assert json.loads((run / "config.json").read_text())["init_policy"] == str((tmp_path / "init").resolve())

    for n in ("wnwwnw", "lnllnl"):
        runs = load_trajdata(run / "data" / "policy" / f"{n}.npz")
        meta = load_rollouts(run / "data" / "policy" / f"{n}.npz").meta
        assert runs.states.shape[:2] == (2, 31) and meta["source"] == "policy"
        assert meta["sim"] == json.loads(json.dumps(asdict(cfg.sim.world())))  # the run's world, recorded
    model_1 = json.loads((run / "stages" / "model_1.json").read_text())["summary"]
    from policy.data import load_rollouts as load_design_rollouts

    random = load_design_rollouts(run / "data" / "random", ["wnwwnw", "lnllnl"])
    random_train = sum(r.split(0.1, seed=0)[0].num_episodes for r in random.values())
    assert model_1["model_train_episodes"] == random_train + 2 * 2  # the splines and the policy's runs
    # round(0.5 x 3) = 2 of iteration 1's MPC runs start where the init policy drove (joint noise), 1 from rest
    mpc = load_trajdata(run / "iter1" / "trajopt" / "lnllnl.npz")
    assert not np.allclose(mpc.states[0, 0], mpc.states[2, 0]) and not np.allclose(mpc.states[1, 0], mpc.states[2, 0])
    # iteration 1 has a DAgger stage (iteration 1 of a run from nothing has no student to relabel)
    labelled = load_dagger(run / "iter1" / "dagger" / "wnwwnw.npz")
    assert labelled.states.shape[0] == 2 and labelled.labelled.sum() > 0
    # keep_best: the init policy was evaluated (eval_0) and the better of it and the cloning is iteration 1's,
    # compared on the mean of the from-rest metric and one evaluation from perturbed starts
    eval_0 = json.loads((run / "stages" / "eval_0.json").read_text())["summary"]
    init_metric, init_select = eval_0["policy_metric_all"], eval_0["policy_select_all"]
    assert init_select == pytest.approx((init_metric + eval_0["policy_noise_metric_all"]) / 2)
    assert eval_0["policy_noise_metric_all"] != init_metric  # other starts, other runs
    eval_1 = json.loads((run / "stages" / "eval_1.json").read_text())["summary"]
    assert eval_1["kept_best"] == int(init_select > eval_1["cloned_select_all"])
    assert eval_1["policy_select_all"] == max(init_select, eval_1["cloned_select_all"])
    assert eval_1["policy_metric_all"] == (init_metric if eval_1["kept_best"] else eval_1["cloned_metric_all"])
    assert (run / "iter1" / "policy_cloned").exists() == bool(eval_1["kept_best"])
    # the cloning went on from the init policy: 20 small steps leave it far nearer it than a fresh network
    cloning = "policy_cloned" if eval_1["kept_best"] else "policy"
    trained = load_checkpoint(run / "iter1" / cloning, kind="policy")[0]
    torch.manual_seed(cfg.seed + 1)
    fresh = build_policy(DEFAULT_CATALOG, cfg.bc.gnn())
    distance = lambda a, b: sum(float((x - y).detach().abs().sum())  # noqa: E731
                                for x, y in zip(a.parameters(), b.parameters(), strict=True))
    assert 0 < distance(trained, init) < 0.2 * distance(trained, fresh)


def test_a_search_run_has_no_model_clones_every_rounds_labels_and_cannot_take_a_model_later(tmp_path: Path) -> None:
    import torch

    from modules_hw.catalog import DEFAULT_CATALOG
    from policy.checkpoint import make_manifest, save_checkpoint
    from policy.dagger import load_dagger
    from policy.policy_net import build_policy

    cfg = load_config(_write(tmp_path / "tiny.toml", TINY))
    torch.manual_seed(5)
    save_checkpoint(tmp_path / "init", build_policy(DEFAULT_CATALOG, cfg.bc.gnn()),
                    make_manifest("policy", "gnn", DEFAULT_CATALOG, cfg.bc.gnn(), dt=1 / 12, trained=True))
    search = ('init_policy = "init"\n' + TINY.replace("[bc]\n", "[bc]\nmpc_runs = false\nkeep_best = true\ndata_iterations = 0\n")
              + "\n[dagger]\nruns_per_design = 2\nsearch = 3\nsearch_std = 0.3\nstart_noise_share = 1.0\n")
    config, run = _write(tmp_path / "search.toml", search), tmp_path / "run"
    assert load_config(config).model_free
    assert run_from_config(config, run) == 0
    done = sorted(p.stem for p in (run / "stages").glob("*.json"))
    assert done == ["bc_1", "bc_2", "dagger_1", "dagger_2", "eval_0", "eval_1", "eval_2", "final"]
    assert not (run / "data").exists() and not (run / "iter1" / "model").exists()  # no data, model or MPC runs
    # each round's labels: the search's (no model), every run from a perturbed start, some candidate winning
    for i in (1, 2):
        labels = json.loads((run / "stages" / f"dagger_{i}.json").read_text())["summary"]
        assert 0 < labels["dagger_teacher_labels"] <= labels["dagger_labels"]
        assert labels["dagger_zero_seed_labels"] == 0
        found = load_dagger(run / f"iter{i}" / "dagger" / "lnllnl.npz")
        assert found.states.shape[:2] == (2, 21)  # trajopt.replans x execute steps
        assert not np.allclose(found.states[0, 0], found.states[1, 0])  # two perturbed starts, not the rest pose
    # iteration 2 clones both rounds' labels: twice about as many pairs as iteration 1
    pairs = [json.loads((run / "stages" / f"bc_{i}.json").read_text())["summary"]["pairs"] for i in (1, 2)]
    assert 1.5 * pairs[0] < pairs[1] < 2.5 * pairs[0]
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [r["iteration"] for r in rows] == ["1", "2"] and "dagger_student_metric" in rows[0]
    assert "mpc_metric" not in rows[0] and (run / "policy" / "manifest.json").exists()
    # a new run that also clones those two rounds' labels (label_dirs, relative to its config file) has
    # three rounds' pairs in its first cloning
    more_labels = search.replace("[dagger]\n", '[dagger]\nlabel_dirs = ["run/iter1/dagger", "run/iter2/dagger"]\n')
    assert run_from_config(_write(tmp_path / "labels.toml", more_labels.replace("iterations = 2", "iterations = 1")),
                           tmp_path / "run_labels") == 0
    first = json.loads((tmp_path / "run_labels" / "stages" / "bc_1.json").read_text())["summary"]["pairs"]
    assert 2.5 * pairs[0] < first < 3.5 * pairs[0]
    with pytest.raises(TrainConfigError, match=r"label_dirs 'nowhere' is not a directory of label files"):
        load_config(_write(tmp_path / "bad.toml", search.replace("[dagger]\n", '[dagger]\nlabel_dirs = ["nowhere"]\n')))
    with pytest.raises(TrainConfigError, match=r"label_dirs must be a list of strings, got 'run'"):
        load_config(_write(tmp_path / "bad.toml", search.replace("[dagger]\n", '[dagger]\nlabel_dirs = "run"\n')))
    # an extension may change the search's settings, but not give the model-free run a model
    assert run_from_config(_write(tmp_path / "more.toml", search.replace("iterations = 2", "iterations = 3")
                                  .replace("search_std = 0.3", "search_std = 0.2")), run) == 0
    assert (run / "stages" / "dagger_3.json").exists() and not (run / "iter3" / "model").exists()
    with pytest.raises(TrainConfigError, match="no model or MPC runs .*start a new run directory"):
        run_from_config(_write(tmp_path / "model.toml", search.replace("iterations = 2", "iterations = 4")
                               .replace("mpc_runs = false", "mpc_runs = true")), run)


def test_an_init_policy_must_be_a_gnn_policy_of_the_clonings_widths(tmp_path: Path) -> None:
    import torch

    from modules_hw.catalog import DEFAULT_CATALOG
    from policy.checkpoint import make_manifest, save_checkpoint
    from policy.mbrl import check_init_policy
    from policy.policy_net import build_policy

    cfg = load_config(_write(tmp_path / "tiny.toml", TINY))
    narrow = replace(cfg.bc, hidden=20).gnn()
    save_checkpoint(tmp_path / "narrow", build_policy(DEFAULT_CATALOG, narrow),
                    make_manifest("policy", "gnn", DEFAULT_CATALOG, narrow, dt=1 / 12))
    with_init = _write(tmp_path / "from.toml", 'base = "tiny.toml"\ninit_policy = "narrow"\n')
    with pytest.raises(TrainConfigError, match=r"init_policy .*narrow: its widths differ from \[bc\]'s: hidden 20 "
                                               r"\(config 32\)"):
        check_init_policy(load_config(with_init))
    with pytest.raises(TrainConfigError, match="its widths differ"):
        run_from_config(with_init, tmp_path / "run")
    assert not (tmp_path / "run" / "data").exists()  # refused before anything ran
    model = tmp_path / "model"
    save_checkpoint(model, torch.nn.Linear(1, 1), make_manifest("model", "gnn", DEFAULT_CATALOG, narrow))
    with pytest.raises(TrainConfigError, match="init_policy: .*model"):
        check_init_policy(load_config(_write(tmp_path / "m.toml", 'base = "tiny.toml"\ninit_policy = "model"\n')))


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


BAD_CONFIGS = [
    ("[model]\nhiden = 3\n", "unknown key.*hiden"),
    ("designs = 'llllxl'\n", "llllxl"),
    ("[bc]\nsteps = 'many'\n", "steps must be a int"),
    ("[collect]\nknot_every = [10, 0]\n", "knot_every"),
    ("[collect]\nperiodic_per_joint = -1\n", r"collect\.periodic_per_joint must be an integer >= 0, got -1"),
    ("[collect]\ngait_per_joint = 1.5\n", r"\[collect\]: gait_per_joint must be a int, got 1\.5"),
    ("[dagger]\nzero_seeds = 1\n", r"\[dagger\]: zero_seeds must be a bool, got 1"),
    ("[dagger]\nverify = \"yes\"\n", r"\[dagger\]: verify must be a bool, got .yes."),
    ("[eval]\nstart_noise_seeds = -1\n", r"\[eval\]: .*start_noise_seeds and validation_goals 0 or more, got 4, 0, -1"),
    ("[eval]\nvalidation_goals = -3\n", r"\[eval\]: .*validation_goals 0 or more, got 4, 0, 0, -3"),
    ("[dagger]\nevery = 0\n", r"\[dagger\]: runs_per_design must be 0 \(off\) or more and every"),
    ("[model]\nnll_beta = 1.5\n", r"model\.nll_beta must lie in \[0, 1\], got 1\.5"),
    ("[bc]\ndata_iterations = -2\n", r"bc\.data_iterations must be 0 \(all\) or more, got -2"),
    ("[trajopt]\nstart_states = 'policy'\n", r"trajopt\.start_states must be one of mpc, student, got 'policy'"),
    ("[collect]\npolicy_runs_per_design = 2\n", r"collect\.policy_runs_per_design needs a policy to drive: set "
                                                 r"init_policy"),
    ("[bc]\nmpc_runs = false\n\n[dagger]\nruns_per_design = 4\n", r"bc\.mpc_runs = false clones the DAgger labels "
                                                                   r"alone, .* set dagger\.runs_per_design and init_policy"),
    ("[collect]\npolicy_noise = -0.1\n", r"collect\.policy_noise must be >= 0, got -0\.1"),
    ("[dagger]\nsearch = -1\n", r"\[dagger\]: search and search_tail must be 0 or more and search_std above 0, "
                                r"got -1, 0, 0\.15"),
    ("[dagger]\nsearch = 4\nsearch_std = 0\n", r"search_std above 0, got 4, 0, 0\.0"),
    ("[dagger]\nstart_noise_share = 1.5\n", r"\[dagger\]: start_noise_share must lie in \[0, 1\], got 1\.5"),
    ("[dagger]\nsearch = 4\nzero_seeds = true\n", r"search plans with no model, so zero_seeds"),
    ("[dagger]\nsearch = 4\n", r"dagger\.search labels the student's runs: set dagger\.runs_per_design"),
    ("init_policy = 'nowhere'\n", r"init_policy 'nowhere' is not a checkpoint directory \(no .*nowhere"),
]
"""A config text and the error it must raise (a regular expression)."""


@pytest.mark.parametrize(("text", "error"), BAD_CONFIGS)
def test_config_errors_name_the_problem(tmp_path: Path, text: str, error: str) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    with pytest.raises(TrainConfigError, match=error):
        load_config(bad)


def test_a_missing_config_is_refused_and_a_scalar_knot_every_accepted(tmp_path: Path) -> None:
    with pytest.raises(TrainConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    good = tmp_path / "good.toml"
    good.write_text("[collect]\nknot_every = 3\n")
    assert load_config(good).collect.knot_every == (3,)


def test_a_config_may_start_from_a_base(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from policy.mbrl_config import dump_toml, resolve_toml

    (tmp_path / "sub").mkdir()
    base = tmp_path / "base.toml"
    base.write_text(TINY)
    mid = tmp_path / "sub" / "mid.toml"  # a base's path is relative to the file that names it
    mid.write_text('base = "../base.toml"\nseed = 3\n\n[model]\nhidden = 40\n')
    top = tmp_path / "top.toml"
    top.write_text('base = "sub/mid.toml"\n\n[model]\nrefit_steps = 11\n')
    plain = load_config(base)
    cfg = load_config(top)
    # a table merges key by key: the model keeps the base's other settings
    assert cfg == replace(plain, seed=3, model=replace(plain.model, hidden=40, refit_steps=11))
    data, chain = resolve_toml(top)
    assert chain == [top, mid, mid.parent / "../base.toml"] and "base" not in data
    # the merged settings written out load to the same config
    flat = tmp_path / "flat.toml"
    flat.write_text(dump_toml(data, "header line\nsecond line"))
    assert flat.read_text().startswith("# header line\n# second line\n")
    assert load_config(flat) == cfg

    # robotd train --print-config shows the same merged settings, and refuses a bad file by name
    from robotd.cli import main

    assert main(["train", "--config", str(top), "--print-config"]) == 0
    printed = tmp_path / "printed.toml"
    printed.write_text(capsys.readouterr().out)
    text = printed.read_text()
    assert text.startswith("# ") and "resolved" in text and "top.toml" in text and load_config(printed) == cfg

    bad = tmp_path / "bad.toml"
    bad.write_text('[model]\nhiden = 3\n')
    assert main(["train", "--config", str(bad), "--print-config"]) == 2
    assert "unknown key(s) hiden" in capsys.readouterr().err
    bad.write_text('base = "nowhere.toml"\n')
    with pytest.raises(TrainConfigError, match=r"bad\.toml: base 'nowhere\.toml' does not exist"):
        load_config(bad)
    bad.write_text("base = 3\n")
    with pytest.raises(TrainConfigError, match="base must be the path of another config file, got 3"):
        load_config(bad)
    loop = tmp_path / "loop.toml"
    loop.write_text('base = "bad.toml"\n')
    bad.write_text('base = "loop.toml"\n')
    with pytest.raises(TrainConfigError, match=r"cycle: .*bad\.toml -> .*loop\.toml -> .*bad\.toml"):
        load_config(bad)
    # an error in a base names the file and its bases
    bad.write_text('base = "sub/mid.toml"\n\n[model]\nhiden = 3\n')
    with pytest.raises(TrainConfigError, match=r"bad\.toml \(with bases .*mid\.toml, .*base\.toml\).*hiden"):
        load_config(bad)
    mid.write_text('base = "../base.toml"\n[model\n')
    with pytest.raises(TrainConfigError, match=r"mid\.toml is not valid TOML"):
        load_config(top)


def test_shipped_configs_load(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[1] / "configs"
    paper, cpu = load_config(root / "paper.toml"), load_config(root / "cpu.toml")
    assert paper.iterations == 3 and paper.model.first_steps == 10000 and paper.bc.steps == 7000
    assert len(paper.designs) == 12 and len(cpu.designs) == 12
    assert cpu.trajopt.horizon == 20 and cpu.trajopt.execute == 10
    long = load_config(root / "cpu_long.toml")
    assert long.model.first_steps > cpu.model.first_steps and long.collect == cpu.collect
    data = load_config(root / "cpu_data.toml")
    assert data.collect.rollouts_per_joint == 3 * cpu.collect.rollouts_per_joint and data.model == replace(
        long.model, first_max_seconds=data.model.first_max_seconds)
    # the beta-NLL configs: cpu_data.toml with the loss and the refits changed, nothing else
    refits = {"nll_beta": 1.0, "refit_steps": 1000, "refit_max_seconds": 900.0}
    extend = load_config(root / "cpu_data_beta.toml")
    assert extend == replace(data, iterations=5, model=replace(data.model, **refits))
    beta = load_config(root / "cpu_beta.toml")
    assert beta == replace(data, iterations=2, model=replace(data.model, first_max_seconds=2400.0, **refits))
    # the shipped policy's: cpu_beta.toml with three iterations and periodic rollouts, nothing else
    periodic = load_config(root / "cpu_beta_periodic.toml")
    assert periodic == replace(beta, iterations=3, collect=replace(beta.collect, periodic_per_joint=8))
    gait = load_config(root / "cpu_beta_gait.toml")
    assert gait == replace(periodic, collect=replace(periodic.collect, gait_per_joint=8))
    gait_long = load_config(root / "cpu_beta_gait_long.toml")
    assert gait_long == replace(gait, iterations=4, model=replace(gait.model, refit_steps=3000, refit_max_seconds=3000.0))
    strat = load_config(root / "cpu_beta_periodic_strat.toml")
    assert strat == replace(periodic, trajopt=replace(periodic.trajopt, stratified_goals=True))
    runs48 = load_config(root / "cpu_beta_runs48.toml")
    assert runs48 == replace(beta, trajopt=replace(beta.trajopt, runs_per_design=48))
    student = load_config(root / "cpu_beta_runs48_student.toml")
    assert student == replace(runs48, trajopt=replace(runs48.trajopt, start_states="student"))
    for short, name in ((runs48, "cpu_beta_runs48_refit"), (student, "cpu_beta_runs48_student_refit")):
        refit = replace(short.model, refit_steps=3000, refit_max_seconds=1500.0)
        assert load_config(root / f"{name}.toml") == replace(short, iterations=3, model=refit)
    # the A/B test of the twelfth run's fourth iteration: a 3000-step refit, with and without walking data
    runs48_refit = load_config(root / "cpu_beta_runs48_refit.toml")
    long48 = load_config(root / "cpu_beta_runs48_long.toml")
    assert long48 == replace(runs48_refit, iterations=4, model=replace(runs48_refit.model, refit_max_seconds=4200.0))
    assert load_config(root / "cpu_beta_runs48_long5.toml") == replace(long48, iterations=5)  # its fifth iteration
    walking = replace(long48.collect, periodic_per_joint=8, gait_per_joint=8)
    gait_long48 = load_config(root / "cpu_beta_runs48_gait_long.toml")
    assert gait_long48 == replace(long48, collect=walking)
    # its extensions by a fifth, a sixth and a seventh iteration: the same refit again, on the same walking data
    for n in (5, 6, 7):
        assert load_config(root / f"cpu_beta_runs48_gait_long{n}.toml") == replace(gait_long48, iterations=n)
    # and an eighth that spends its time on the teacher's runs: a short refit, 3x the MPC runs, longer cloning
    assert load_config(root / "cpu_beta_runs48_gait_long8.toml") == replace(
        gait_long48, iterations=8, model=replace(gait_long48.model, refit_steps=1000),
        trajopt=replace(gait_long48.trajopt, runs_per_design=144),
        bc=replace(gait_long48.bc, steps=12000, max_seconds=1200.0))
    # and a ninth: 1.5x the eighth's MPC runs and a longer cloning
    long8 = load_config(root / "cpu_beta_runs48_gait_long8.toml")
    assert load_config(root / "cpu_beta_runs48_gait_long9.toml") == replace(
        long8, iterations=9, trajopt=replace(long8.trajopt, runs_per_design=216),
        bc=replace(long8.bc, steps=15000, max_seconds=1500.0))
    # and a tenth whose model also trains on every episode's mirror image, with the eighth's MPC runs
    long9 = load_config(root / "cpu_beta_runs48_gait_long9.toml")
    assert load_config(root / "cpu_beta_runs48_gait_long10.toml") == replace(
        long9, iterations=10, model=replace(long9.model, mirror=True),
        trajopt=replace(long9.trajopt, runs_per_design=144))
    # the same recipe from nothing in a world with soft contacts; every other config keeps rigid ones
    soft_config = load_config(root / "cpu_soft.toml")
    assert soft_config == replace(gait_long48, sim=SimSection(contact_stiffness=30000.0))
    assert load_config(root / "cpu_soft6.toml") == replace(soft_config, iterations=6)
    soft8 = load_config(root / "cpu_soft8.toml")
    assert soft8 == replace(
        soft_config, iterations=8, bc=replace(soft_config.bc, data_iterations=6, steps=10000, max_seconds=0.0))
    soft9s = load_config(root / "cpu_soft9s.toml")
    assert soft9s == replace(soft8, iterations=9, trajopt=replace(soft8.trajopt, start_states="student"))
    assert load_config(root / "cpu_soft10d.toml") == replace(
        soft9s, iterations=10, dagger=DaggerConfig(runs_per_design=24))
    # going on from the shipped policy (its path taken from the config file's directory)
    assert load_config(root / "cpu_soft_from_policy.toml") == replace(
        soft_config, iterations=2, init_policy=str((root.parent / "robotd" / "assets" / "policy").resolve()),
        collect=replace(soft_config.collect, policy_runs_per_design=160),
        trajopt=replace(soft_config.trajopt, start_states="student"), dagger=DaggerConfig(runs_per_design=24),
        bc=replace(soft_config.bc, data_iterations=0, steps=6000, max_seconds=0.0, lr=0.0015, lr_final_factor=0.05,
                   keep_best=True))
    from_policy = load_config(root / "cpu_soft_from_policy.toml")
    assert load_config(root / "cpu_soft_from_policy_verify.toml") == replace(
        from_policy, iterations=1, dagger=replace(from_policy.dagger, verify=True))
    verify = load_config(root / "cpu_soft_from_policy_verify.toml")
    assert load_config(root / "cpu_soft_from_policy_verify_more.toml") == replace(
        verify, iterations=5, dagger=replace(verify.dagger, zero_seeds=True),
        bc=replace(verify.bc, mpc_runs=False, steps=1000))
    more = load_config(root / "cpu_soft_from_policy_verify_more.toml")
    assert load_config(root / "cpu_soft_from_policy_verify_6.toml") == replace(
        more, iterations=6, model=replace(more.model, refit_steps=2000),
        trajopt=replace(more.trajopt, iters_first=15))
    # the search rounds from the shipped policy: no model, the search's labels alone, a short slow fine-tune
    searched = load_config(root / "cpu_search.toml")
    assert searched == replace(
        from_policy, iterations=4,
        dagger=replace(from_policy.dagger, search=8, search_std=0.15, start_noise_share=0.5),
        bc=replace(from_policy.bc, mpc_runs=False, steps=500, lr=0.0005),
        eval=replace(from_policy.eval, start_noise_seeds=4, validation_goals=12))
    assert searched.model_free and not more.model_free
    from_policy_names = ("cpu_soft_from_policy.toml", "cpu_soft_from_policy_verify.toml",
                         "cpu_soft_from_policy_verify_more.toml", "cpu_soft_from_policy_verify_6.toml",
                         "cpu_search.toml")
    assert all(load_config(p).init_policy == "" for p in root.glob("*.toml")
               if p.name not in ("robot.example.toml", *from_policy_names))  # from nothing everywhere else
    assert all(load_config(p).dagger == DaggerConfig() for p in root.glob("*.toml")
               if p.name not in ("robot.example.toml", "cpu_soft10d.toml", *from_policy_names))
    soft = [p.name for p in root.glob("*.toml")
            if p.name not in ("robot.example.toml", "cpu_soft.toml", "cpu_soft6.toml", "cpu_soft8.toml",
                              "cpu_soft9s.toml", "cpu_soft10d.toml", *from_policy_names)
            and load_config(p).sim != SimSection()]
    assert not soft, soft
    # every config, its bases merged in and written out as one file (RUN/config.toml), loads to itself
    from policy.mbrl import resolved_config_text

    for path in sorted(root.glob("*.toml")):
        if path.name != "robot.example.toml":
            flat = tmp_path / path.name
            flat.write_text(resolved_config_text(path))
            assert "base =" not in flat.read_text() and load_config(flat) == load_config(path), path.name


def test_model_fit_resumes_mid_stage_to_the_same_weights(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A fit killed between checkpoints continues from the last one and ends where an unbroken fit ends."""
    import torch

    from policy import mbrl_model
    from policy.data import save_rollouts, synthetic_rollouts
    from policy.train_model import ModelTrainer

    torch.set_num_threads(1)
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    cfg = load_config(config)
    data = tmp_path / "random"
    data.mkdir()
    for i, name in enumerate(cfg.designs):
        save_rollouts(data / f"{name}.npz", synthetic_rollouts(Design.from_name(name), 12, 12, seed=i))
    monkeypatch.setattr(mbrl_model, "CHECKPOINT_SECONDS", -1.0)  # a checkpoint after every step

    torch.manual_seed(0)
    unbroken = mbrl_model.fit_model(cfg, data, [], None, tmp_path / "a", seed=0, progress=False)

    original = ModelTrainer.train_step

    def dies_at_step_25(self: ModelTrainer) -> float:
        if self.step == 25:
            raise KeyboardInterrupt
        return original(self)

    monkeypatch.setattr(ModelTrainer, "train_step", dies_at_step_25)
    torch.manual_seed(0)
    with pytest.raises(KeyboardInterrupt):
        mbrl_model.fit_model(cfg, data, [], None, tmp_path / "b", seed=0, progress=False)
    partial = torch.load(tmp_path / "b" / "trainer.pt", weights_only=True)
    assert partial["step"] == 25 and partial["seconds"] > 0
    monkeypatch.setattr(ModelTrainer, "train_step", original)
    torch.manual_seed(123)  # a fresh initialisation would differ: the resumed fit must not make one
    resumed = mbrl_model.fit_model(cfg, data, [], None, tmp_path / "b", seed=0, progress=False)

    assert resumed["model_steps"] == unbroken["model_steps"] == cfg.model.first_steps
    assert not (tmp_path / "b" / "trainer.pt").exists()
    wa = torch.load(tmp_path / "a" / "weights.pt", weights_only=True)
    wb = torch.load(tmp_path / "b" / "weights.pt", weights_only=True)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.allclose(wa[k], wb[k], atol=1e-6), k


def test_model_fit_trains_on_the_periodic_rollouts_too_and_validates_on_the_splines(tmp_path: Path) -> None:
    import torch

    from policy import mbrl_model
    from policy.data import save_rollouts, synthetic_rollouts

    torch.set_num_threads(1)
    config = tmp_path / "tiny.toml"
    config.write_text(TINY.replace("workers = 1\n", "workers = 1\nperiodic_per_joint = 1\n", 1)
                      .replace("first_steps = 40", "first_steps = 2"))
    cfg = load_config(config)
    assert cfg.collect.periodic_per_joint == 1
    for kind, episodes in (("random", 10), ("periodic", 7)):
        (tmp_path / kind).mkdir()
        for i, name in enumerate(cfg.designs):
            save_rollouts(tmp_path / kind / f"{name}.npz",
                          synthetic_rollouts(Design.from_name(name), episodes, 12, seed=i + 10 * episodes))
    with_periodic = mbrl_model.fit_model(cfg, tmp_path / "random", [], None, tmp_path / "a", seed=0, progress=False,
                                         extra_dirs={tmp_path / "periodic": cfg.designs})
    assert with_periodic["model_train_episodes"] == len(cfg.designs) * (9 + 7)  # 9 of 10 splines, all periodic
    off = replace(cfg, collect=replace(cfg.collect, periodic_per_joint=0))
    without = mbrl_model.fit_model(off, tmp_path / "random", [], None, tmp_path / "b", seed=0, progress=False)
    assert without["model_train_episodes"] == len(cfg.designs) * 9
    assert with_periodic["model_val_baseline"] == without["model_val_baseline"]  # the same held-out splines


def test_model_mirror_trains_on_every_episode_and_its_mirror_image(tmp_path: Path) -> None:
    """model.mirror doubles a symmetric design's training episodes with their exact mirror images;
    an asymmetric design gets its mirror design's episodes, mirrored; validation is unchanged."""
    import torch

    from policy import mbrl_model
    from policy.data import save_rollouts, synthetic_rollouts
    from policy.mirror import joint_mirror

    torch.set_num_threads(1)
    config = tmp_path / "tiny.toml"
    config.write_text(TINY.replace("first_steps = 40", "first_steps = 2"))
    cfg = load_config(config)
    (tmp_path / "random").mkdir()
    for i, name in enumerate(cfg.designs):
        save_rollouts(tmp_path / "random" / f"{name}.npz", synthetic_rollouts(Design.from_name(name), 10, 12, seed=i))
    plain = mbrl_model.fit_model(cfg, tmp_path / "random", [], None, tmp_path / "a", seed=0, progress=False)
    mirrored = replace(cfg, model=replace(cfg.model, mirror=True))
    both = mbrl_model.fit_model(mirrored, tmp_path / "random", [], None, tmp_path / "b", seed=0, progress=False)
    assert all(Design.from_name(n).is_symmetric() for n in cfg.designs)
    assert both["model_train_episodes"] == 2 * plain["model_train_episodes"] == len(cfg.designs) * 18
    assert both["model_val_baseline"] == plain["model_val_baseline"]

    car = synthetic_rollouts(Design.from_name("wnwwnw"), 3, 5, seed=1)
    twin = mbrl_model.mirror_rollouts(car)
    back = mbrl_model.mirror_rollouts(twin)
    np.testing.assert_allclose(back.states, car.states, atol=1e-6)
    np.testing.assert_allclose(twin.actions, joint_mirror(car.design)(car.actions), atol=1e-6)
    left = synthetic_rollouts(Design.from_name("lwllnw"), 2, 5, seed=2)
    right = synthetic_rollouts(Design.from_name("wnllwl"), 3, 5, seed=3)
    merged = mbrl_model.with_mirror_episodes({"lwllnw": left, "wnllwl": right})
    assert merged["lwllnw"].num_episodes == 5 and merged["wnllwl"].num_episodes == 5
    np.testing.assert_allclose(merged["lwllnw"].states[2:], mbrl_model.mirror_rollouts(right).states, atol=1e-6)


def test_dagger_goals_turn_with_the_spread_asked_for(tmp_path: Path) -> None:
    from policy.dagger import make_tasks

    cfg = load_config(_write(tmp_path / "tiny.toml", TINY))
    kw: dict[str, Any] = {"runs": 400, "model": tmp_path, "policy": tmp_path, "out": tmp_path, "every": 2, "workers": 1}
    paper = make_tasks(cfg, ["wnwwnw"], np.random.default_rng(0), **kw)[0].goals
    wide = make_tasks(cfg, ["wnwwnw"], np.random.default_rng(0), turn_std=1.0, **kw)[0].goals
    assert paper[:, 2].std() == pytest.approx(0.3 * 1.1, rel=0.15), "the paper's training goals by default"
    assert wide[:, 2].std() > 2.0 * paper[:, 2].std() and np.abs(wide[:, 2]).max() <= 1.1
    np.testing.assert_array_equal(wide[:, :2], paper[:, :2])  # only the turning rate is drawn wider
