"""Smooth random actions, parallel collection on real PyBullet, and the on-disk format."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from modules_hw.design import Design
from sim_backend.env import ModularEnv
from sim_backend.rollouts import (
    RolloutFormatError,
    collect,
    load_rollouts,
    periodic_random_actions,
    smooth_random_actions,
)


def test_smooth_random_actions_pass_through_their_knots_and_stay_smooth() -> None:
    a = smooth_random_actions(np.random.default_rng(0), 4, T=100)
    knots = np.random.default_rng(0).normal(0.0, 0.75, size=(11, 4))
    assert a.shape == (100, 4)
    assert a.min() >= -1.0 and a.max() <= 1.0
    np.testing.assert_allclose(a[::10], np.clip(knots[:10], -1, 1), atol=1e-12)
    white = np.random.default_rng(1).normal(0.0, 0.75, size=(100, 4))
    assert np.abs(np.diff(a, 2, axis=0)).mean() < 0.1 * np.abs(np.diff(white, 2, axis=0)).mean()
    many = smooth_random_actions(np.random.default_rng(2), 2000, T=100)
    clipped_normal = np.clip(np.random.default_rng(3).normal(0.0, 0.75, 200_000), -1, 1)
    assert many[::10].std() == pytest.approx(clipped_normal.std(), rel=0.03)


def test_collect_round_trips_and_does_not_depend_on_the_worker_count(tmp_path: Path) -> None:
    designs = ["wnwwnw", "lnwwnl"]
    two = collect(designs, 1, tmp_path / "two", workers=2, seed=5, T=20, show_progress=False)
    collect(designs, 1, tmp_path / "one", workers=1, seed=5, T=20, show_progress=False)
    assert sorted(p.name for p in two) == ["lnwwnl.npz", "wnwwnw.npz"]
    for name in designs:
        a, b = load_rollouts(tmp_path / "two" / f"{name}.npz"), load_rollouts(tmp_path / "one" / f"{name}.npz")
        design = Design.from_name(name)
        assert a.design == design and len(a) == design.num_joints
        assert a.states.dtype == np.float32 and a.states.shape[1] == 21
        assert a.actions.shape == a.torques.shape == (len(a), 20, design.num_joints)
        assert a.valid.dtype == bool and a.valid.shape == (len(a), 20)
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.actions, b.actions)
        assert a.meta["joint_names"] == design.joint_names() and a.meta["seed"] == 5
        assert a.dt == pytest.approx(1 / 12)
        with ModularEnv(design) as env:
            assert a.slices == env.state_slices
        parts = a.module_states()
        assert [p.shape[-1] for p in parts] == [design.catalog[m.type].state_dim for m in design.modules]
        assert np.abs(a.torques).max() > 0.1
        assert np.abs(a.states[:, -1, :2] - a.states[:, 0, :2]).max() > 0.01  # the robots move


def test_same_seed_same_data_other_seed_other_data(tmp_path: Path) -> None:
    first = load_rollouts(collect(["wnwwnw"], 1, tmp_path / "a", workers=1, seed=1, T=10, show_progress=False)[0])
    again = load_rollouts(collect(["wnwwnw"], 1, tmp_path / "b", workers=1, seed=1, T=10, show_progress=False)[0])
    other = load_rollouts(collect(["wnwwnw"], 1, tmp_path / "c", workers=1, seed=2, T=10, show_progress=False)[0])
    np.testing.assert_array_equal(first.states, again.states)
    assert not np.allclose(first.actions, other.actions)


def test_raising_the_count_extends_the_data_to_what_one_collection_gives(tmp_path: Path, caplog: Any) -> None:
    kw: dict[str, Any] = {"workers": 1, "seed": 3, "T": 8, "show_progress": False}
    collect(["wnwwnw"], 1, tmp_path / "grown", **kw)
    small = load_rollouts(tmp_path / "grown" / "wnwwnw.npz")
    collect(["wnwwnw"], 2, tmp_path / "grown", **kw)
    collect(["wnwwnw"], 2, tmp_path / "direct", **kw)
    grown, direct = load_rollouts(tmp_path / "grown" / "wnwwnw.npz"), load_rollouts(tmp_path / "direct" / "wnwwnw.npz")
    assert len(grown) == 2 * len(small) == len(direct)
    for key in ("states", "actions", "torques", "valid"):
        np.testing.assert_array_equal(getattr(grown, key), getattr(direct, key))
    np.testing.assert_array_equal(grown.states[: len(small)], small.states)  # the old rollouts were kept
    # other settings: collected afresh, with the reason logged
    with caplog.at_level("WARNING", logger="sim_backend.rollouts"):
        collect(["wnwwnw"], 2, tmp_path / "grown", **{**kw, "seed": 4})
    assert "other settings (seed)" in caplog.text
    assert not np.array_equal(load_rollouts(tmp_path / "grown" / "wnwwnw.npz").actions, direct.actions)


def test_collection_records_its_world_and_a_file_of_another_world_is_collected_afresh(tmp_path: Path,
                                                                                    caplog: Any) -> None:
    from sim_backend.env import SimConfig

    kw: dict[str, Any] = {"workers": 1, "seed": 3, "T": 8, "show_progress": False}
    path = collect(["wwwwww"], 1, tmp_path, **kw)[0]
    rigid = load_rollouts(path)
    assert SimConfig.from_dict(rigid.meta["sim"]) == SimConfig()
    # a file written before the contact settings existed holds no contact keys: it is still this world's
    old = {**rigid.meta, "sim": {k: v for k, v in rigid.meta["sim"].items() if not k.startswith("contact_")}}
    np.savez(path, states=rigid.states, actions=rigid.actions, torques=rigid.torques, valid=rigid.valid,
             meta=np.array(json.dumps(old)))
    with caplog.at_level("WARNING", logger="sim_backend.rollouts"):
        collect(["wwwwww"], 1, tmp_path, **kw)
    assert "other settings" not in caplog.text and "contact_stiffness" not in load_rollouts(path).meta["sim"]
    soft = SimConfig(contact_stiffness=3e4)
    with caplog.at_level("WARNING", logger="sim_backend.rollouts"):
        collect(["wwwwww"], 1, tmp_path, **kw, sim=soft)
    assert "other settings (sim)" in caplog.text
    again = load_rollouts(path)
    assert SimConfig.from_dict(again.meta["sim"]) == soft
    np.testing.assert_array_equal(again.actions, rigid.actions)  # the same actions, seeded by index ...
    assert np.abs(again.states - rigid.states).max() > 1e-3  # ... driving another robot


def test_a_rollout_that_flips_is_marked_invalid_from_that_step(tmp_path: Path) -> None:
    # the two-legged, two-wheeled lnwwnl falls over often under random actions
    data = load_rollouts(collect(["lnwwnl"], 3, tmp_path, workers=1, seed=0, T=60, show_progress=False)[0])
    flipped = ~data.valid.all(axis=1)
    assert flipped.any()
    for i in np.nonzero(flipped)[0]:
        t = int(np.argmin(data.valid[i]))
        assert not data.valid[i, t:].any() and data.valid[i, :t].all()
        rp = data.states[i, t + 1, 3:5]
        assert np.abs(rp).max() > np.pi / 2 - 1e-3
        np.testing.assert_array_equal(data.states[i, -1], data.states[i, t + 1])


def test_loading_refuses_other_files(tmp_path: Path) -> None:
    path = tmp_path / "x.npz"
    np.savez(path, states=np.zeros(1))
    with pytest.raises(RolloutFormatError, match="robotd collect"):
        load_rollouts(path)
    np.savez(path, states=np.zeros(1), meta=np.array(json.dumps({"format": "robotd-rollouts", "version": 99})))
    with pytest.raises(RolloutFormatError, match="version 99"):
        load_rollouts(path)


def test_cli_collect_writes_and_summarises(tmp_path: Path) -> None:
    out = tmp_path / "data"
    cmd = [sys.executable, "-m", "robotd.cli", "collect", "--designs", "wnwwnw", "--rollouts-per-joint", "1",
           "--workers", "1", "--steps", "5", "--quiet", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "collected 8 rollouts of 1 designs" in proc.stdout
    assert load_rollouts(out / "wnwwnw.npz").states.shape == (8, 6, 24)
    bad = subprocess.run([*cmd[:4], "--designs", "xyz", "--out", str(out)], capture_output=True, text=True,
                         timeout=60, check=False)
    assert bad.returncode == 2 and "--designs" in bad.stderr
    bad = subprocess.run([*cmd[:4], "--knot-every", "10,x", "--out", str(out)], capture_output=True, text=True,
                         timeout=60, check=False)
    assert bad.returncode == 2 and "--knot-every" in bad.stderr
    fast = tmp_path / "fast"
    proc = subprocess.run([*cmd[:-1], str(fast), "--knot-every", "10,2"], capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert load_rollouts(fast / "wnwwnw.npz").meta["knot_every"] == [10, 2]
    sines = tmp_path / "sines"
    proc = subprocess.run([*cmd[:-1], str(sines), "--actions", "periodic"], capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert load_rollouts(sines / "wnwwnw.npz").meta["actions"] == "periodic"
    soft = tmp_path / "soft"
    proc = subprocess.run([*cmd[:-1], str(soft), "--contact-stiffness", "30000"], capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert load_rollouts(soft / "wnwwnw.npz").meta["sim"]["contact_stiffness"] == 30000.0
    bad = subprocess.run([*cmd[:-1], str(soft), "--contact-stiffness", "-1"], capture_output=True, text=True,
                         timeout=60, check=False)
    assert bad.returncode == 2 and "--contact-stiffness: contact_stiffness -1.0" in bad.stderr
    walks = tmp_path / "walks"
    gait = [*cmd[:-1], str(walks), "--actions", "gait"]
    gait[gait.index("--designs") + 1] = "wnwwnw,lnllnl"
    proc = subprocess.run(gait, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "skipping 1 designs without legs: wnwwnw" in proc.stdout
    assert sorted(p.name for p in walks.iterdir()) == ["lnllnl.npz"]
    gait[gait.index("--designs") + 1] = "wnwwnw"
    proc = subprocess.run(gait, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode != 0 and "--actions gait needs designs with legs, and none of wnwwnw has any" in proc.stderr


def test_knot_spacings_cycle_over_rollouts_and_are_recorded(tmp_path: Path) -> None:
    (path,) = collect(["wnwwnw"], 1, tmp_path, workers=1, seed=3, T=30, show_progress=False, knot_every=(10, 2))
    data = load_rollouts(path)
    assert data.meta["knot_every"] == [10, 2]
    change = np.abs(np.diff(data.actions, axis=1)).mean(axis=(1, 2))  # per rollout
    slow, fast = change[0::2], change[1::2]
    assert fast.mean() > 2.5 * slow.mean()
    (plain,) = collect(["wnwwnw"], 1, tmp_path / "plain", workers=1, seed=3, T=30, show_progress=False)
    np.testing.assert_array_equal(load_rollouts(plain).actions[0], data.actions[0])  # index 0: same seed, same knots
    with pytest.raises(ValueError, match="knot_every"):
        collect(["wnwwnw"], 1, tmp_path / "bad", workers=1, T=30, show_progress=False, knot_every=(0,))


def test_periodic_actions_share_one_frequency_and_stay_in_bounds() -> None:
    dt = 1.0 / 12.0
    u = periodic_random_actions(np.random.default_rng(5), 6, T=240, dt=dt)
    assert u.shape == (240, 6) and np.abs(u).max() <= 1.0
    spectrum = np.abs(np.fft.rfft(u, axis=0))
    peaks = spectrum[1:].argmax(axis=0) + 1  # every joint peaks at the one frequency of the call
    assert len(set(peaks.tolist())) == 1
    freq = peaks[0] / (240 * dt)
    assert 0.5 - 1 / 20 <= freq <= 1.5 + 1 / 20  # within a bin of [0.5, 1.5] Hz
    assert np.std(u, axis=0).min() > 0.3 / np.sqrt(2) * 0.9  # amplitudes of at least 0.3
    assert not np.allclose(u[:, 0] / np.abs(u[:, 0]).max(), u[:, 1] / np.abs(u[:, 1]).max())  # own phases


def test_periodic_collection_is_recorded_and_kept_apart_from_the_splines(tmp_path: Path, caplog: Any) -> None:
    kw: dict[str, Any] = {"workers": 1, "seed": 3, "T": 24, "show_progress": False}
    (spline,) = collect(["llllll"], 1, tmp_path, **kw)
    assert "actions" not in load_rollouts(spline).meta  # files of the paper's family keep their old meta
    with caplog.at_level("WARNING", logger="sim_backend.rollouts"):
        (periodic,) = collect(["llllll"], 1, tmp_path, **kw, actions="periodic")
    assert "other settings (actions)" in caplog.text  # the same directory: collected afresh, not mixed
    data = load_rollouts(periodic)
    assert data.meta["actions"] == "periodic"
    spectrum = np.abs(np.fft.rfft(data.actions[0], axis=0))
    assert len(set((spectrum[1:].argmax(axis=0) + 1).tolist())) <= 2  # one frequency (a short window: +-1 bin)
    with pytest.raises(ValueError, match="unknown action family 'sines'"):
        collect(["llllll"], 1, tmp_path / "bad", **kw, actions="sines")
