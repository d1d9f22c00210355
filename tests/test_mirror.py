"""Left/right mirror images (policy.mirror) against PyBullet, and mirrored cloning pairs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from modules_hw.design import Design
from policy.bc import BCData, bc_pairs, mirror_pairs, with_mirror_pairs
from policy.goals import velocity_to_displacement
from policy.mbrl_config import BCConfig
from policy.mirror import MirrorMap, goal_mirror, joint_mirror, policy_input_mirror, state_mirror
from policy.policy_net import PolicyLayout
from policy.trajdata import TrajData


def _mirror_error(name: str, joints: MirrorMap | None = None, steps: int = 8) -> float:
    """Mean |mirror(states of design) - states of mirror design| over a run of smooth random actions."""
    from sim_backend.env import ModularEnv

    design = Design.from_name(name)
    actions = np.clip(np.cumsum(np.random.default_rng(0).normal(0.0, 0.3, (steps, design.num_joints)), 0), -1, 1)
    states, joints = state_mirror(design), joints or joint_mirror(design)
    errors = []
    with ModularEnv(design) as env, ModularEnv(design.mirror()) as twin:
        env.reset(seed=0)
        twin.reset(seed=0)
        for u in actions:
            env.step(u)
            twin.step(joints(u))
            errors.append(np.abs(states(env.flat_state()) - twin.flat_state()).mean())
    return float(np.mean(errors))


@pytest.mark.parametrize("name", ["lwwnnl", "wlnlww"])
def test_the_mirror_run_in_pybullet_is_the_mirror_image(name: str) -> None:
    """Mirrored actions on the mirror design give the mirrored states; any one joint's sign wrong does not."""
    design = Design.from_name(name)
    right = _mirror_error(name)
    # contact-solver round-off only (measured: 0.003 and 0.001; one wrong sign: 0.018 to 0.2)
    assert right < 0.01, right
    joints = joint_mirror(design)
    for k in range(design.num_joints):
        sign = joints.sign.copy()
        sign[k] *= -1
        wrong = _mirror_error(name, MirrorMap(joints.index, sign, joints.offset))
        assert wrong > 3 * right, (design.joint_names()[k], wrong, right)


def test_policy_inputs_of_the_mirrored_states_are_the_mirrored_inputs() -> None:
    """The input map agrees with the state map through the yaw frame, for any pose and goal."""
    design = Design.from_name("lwllnw")
    layout, twin = PolicyLayout.of(design), PolicyLayout.of(design.mirror())
    rng = np.random.default_rng(3)
    states = rng.normal(0.0, 1.0, (50, sum(design.catalog[m.type].state_dim for m in design.modules)))
    goals = rng.normal(0.0, 0.2, (50, 3))
    mirrored = policy_input_mirror(design)(layout.inputs(states, goals))
    np.testing.assert_allclose(mirrored, twin.inputs(state_mirror(design)(states), goal_mirror(goals)), atol=1e-12)


def test_mirroring_twice_is_the_identity_and_a_symmetric_design_maps_onto_itself() -> None:
    design = Design.from_name("lwllnw")
    x = np.random.default_rng(4).normal(size=(5, PolicyLayout.of(design).in_dim))
    back = policy_input_mirror(design.mirror())(policy_input_mirror(design)(x))
    np.testing.assert_allclose(back, x, atol=1e-12)
    car = Design.from_name("wnwwnw")
    assert car.mirror().label() == "wnwwnw"
    joints = joint_mirror(car)  # p1 <-> p6, p3 <-> p4; steer and drive negated
    np.testing.assert_array_equal(joints.index, [6, 7, 4, 5, 2, 3, 0, 1])
    np.testing.assert_array_equal(joints.sign, -np.ones(8))


def _traj(design: Design, runs: int = 4, steps: int = 6) -> TrajData:
    rng = np.random.default_rng(5)
    s = sum(design.catalog[m.type].state_dim for m in design.modules)
    return TrajData(design, rng.normal(size=(runs, steps + 1, s)), rng.uniform(-1, 1, (runs, steps, design.num_joints)),
                    rng.normal(size=(runs, steps, design.num_joints)), np.ones((runs, steps), bool),
                    rng.normal(0.0, 0.2, (runs, 3)))


def test_mirror_pairs_are_the_pairs_of_the_mirrored_runs() -> None:
    """Mirroring cloning pairs equals building pairs from mirrored runs; symmetric designs merge."""
    design = Design.from_name("lwllnw")
    traj = _traj(design)
    cfg = BCConfig()
    joints = joint_mirror(design)
    twin = TrajData(design.mirror(), state_mirror(design)(traj.states), joints(traj.actions), joints(traj.torques),
                    traj.valid, goal_mirror(traj.goals))
    got, want = mirror_pairs(bc_pairs(traj, cfg)), bc_pairs(twin, cfg)
    assert got.design.label() == "wnllwl"
    for field in ("inputs", "u", "tau", "tau_mask", "noise"):
        torch.testing.assert_close(getattr(got, field), getattr(want, field))
    # the goal of the mirrored pair is the mirrored goal
    g = velocity_to_displacement(traj.goals)[0]
    torch.testing.assert_close(got.inputs[0, 5:8], torch.as_tensor(goal_mirror(g), dtype=torch.float32))
    car = bc_pairs(_traj(Design.from_name("wnwwnw")), cfg)
    merged = with_mirror_pairs([car, bc_pairs(traj, cfg)])
    assert [(d.design.label(), len(d)) for d in merged] == [("wnwwnw", 2 * len(car)), ("lwllnw", len(got)),
                                                            ("wnllwl", len(got))]
    assert isinstance(merged[0], BCData)


def test_a_mirror_averaged_runner_is_mirror_equivariant(tmp_path: Path) -> None:
    """act(mirrored inputs) on the mirror design is the mirror of act(inputs); a car told to go
    straight steers symmetrically; off, the network's output is returned unchanged."""
    from policy.checkpoint import fresh_policy_checkpoint, load_checkpoint
    from policy.gnn import GNNConfig
    from policy.layouts import policy_in_dims, policy_inputs
    from policy.runtime import PolicyRunner

    path = fresh_policy_checkpoint(tmp_path / "p", config=GNNConfig(internal=16, message=8, lstm_hidden=8, hidden=32))
    net, manifest = load_checkpoint(path, kind="policy")
    rng = np.random.default_rng(6)
    for name in ("lwllnw", "wnwwnw"):
        design = Design.from_name(name)
        plain = PolicyRunner(net, manifest, design)
        runner = PolicyRunner(net, manifest, design, mirror_average=True)
        twin = runner.for_design(design.mirror())
        assert runner.mirror_average and twin.mirror_average and not plain.mirror_average
        states = [rng.normal(0.0, 0.5, design.catalog[m.type].state_dim) for m in design.modules]
        goal = np.array([0.1, -0.05, 0.2])
        inputs = policy_inputs(design, states, goal)
        flat = np.concatenate(inputs)
        out = np.concatenate(runner.act(inputs))
        widths = [policy_in_dims(design.catalog)[m.type] for m in design.mirror().modules]
        mirrored_in = np.split(policy_input_mirror(design)(flat), np.cumsum(widths)[:-1])
        mirrored_out = np.concatenate(twin.act(mirrored_in))
        joints = joint_mirror(design)
        u, tau = _split_outputs(design, out)
        u_m, tau_m = _split_outputs(design.mirror(), mirrored_out)
        np.testing.assert_allclose(joints(u), u_m, atol=1e-6)
        np.testing.assert_allclose(joints(tau), tau_m, atol=1e-6)
        raw = np.concatenate(plain.act(inputs))
        assert np.abs(raw - out).max() > 1e-3  # an untrained network is far from symmetric
    car = Design.from_name("wnwwnw")
    straight = policy_inputs(car, [np.zeros(car.catalog[m.type].state_dim) for m in car.modules],
                             np.array([0.2, 0.0, 0.0]))
    u, _ = _split_outputs(car, np.concatenate(PolicyRunner(net, manifest, car, mirror_average=True).act(straight)))
    np.testing.assert_allclose(joint_mirror(car)(u), u, atol=1e-6)  # p1 steers as p6 does, mirrored


def _split_outputs(design: Design, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat per-module [u..., tau...] outputs -> (u, tau) in joint order."""
    u, tau, at = [], [], 0
    for m in design.modules:
        j = design.catalog[m.type].num_joints
        u.append(flat[at : at + j])
        tau.append(flat[at + j : at + 2 * j])
        at += 2 * j
    return np.concatenate(u), np.concatenate(tau)


def test_export_sets_the_inference_setting_and_stores_its_evaluation(tmp_path: Path) -> None:
    """policy.export writes a checkpoint that runs mirror-averaged, with the evaluation of exactly that."""
    from policy.checkpoint import CheckpointError, fresh_policy_checkpoint, load_checkpoint, read_manifest
    from policy.evaluate import EvalSettings, evaluate_designs
    from policy.export import main
    from policy.gnn import GNNConfig
    from policy.mbrl import CheckpointPolicy
    from policy.runtime import PolicyRunner

    src = fresh_policy_checkpoint(tmp_path / "p", config=GNNConfig(internal=16, message=8, lstm_hidden=8, hidden=32))
    assert main(["--policy", str(src), "--out", str(tmp_path / "out"), "--mirror-average", "--designs", "wnwwnw",
                 "--workers", "1", "--quiet"]) == 0
    manifest = read_manifest(tmp_path / "out", kind="policy")
    assert manifest["inference"] == {"mirror_average": True, "heading_hold": 0.0}
    assert "evaluation_policy_alone" not in manifest, "without a heading hold the evaluation is the policy's alone"
    assert PolicyRunner.from_checkpoint(tmp_path / "out").mirror_average
    again = evaluate_designs(["wnwwnw"], CheckpointPolicy(tmp_path / "out"), EvalSettings(), 1, False)[0]
    assert manifest["evaluation"]["designs"]["wnwwnw"]["mean"] == pytest.approx(again.mean, abs=1e-9)
    plain = evaluate_designs(["wnwwnw"], CheckpointPolicy(src), EvalSettings(), 1, False)[0]
    assert plain.mean != pytest.approx(again.mean, abs=1e-6)
    net, bad = load_checkpoint(tmp_path / "out", kind="policy")
    with pytest.raises(CheckpointError, match="mirror_average"):
        PolicyRunner(net, {**bad, "inference": {"mirror_average": "yes"}})



def test_asymmetric_mirror_averaging_leaves_designs_that_are_their_own_mirror_alone(tmp_path: Path) -> None:
    """inference.mirror_average = "asymmetric": the average on a design that is not its own mirror image
    (the same as True there), the network's own output on one that is (the same as False), so a symmetric
    legged design may still break symmetry with an alternating gait."""
    from policy.checkpoint import CheckpointError, fresh_policy_checkpoint, load_checkpoint
    from policy.export import main
    from policy.gnn import GNNConfig
    from policy.layouts import policy_inputs
    from policy.runtime import ASYMMETRIC, PolicyRunner

    path = fresh_policy_checkpoint(tmp_path / "p", config=GNNConfig(internal=16, message=8, lstm_hidden=8, hidden=32))
    net, manifest = load_checkpoint(path, kind="policy")
    rng = np.random.default_rng(7)
    for name, symmetric in (("lwllnw", False), ("llllll", True), ("wnwwnw", True)):
        design = Design.from_name(name)
        states = [rng.normal(0.0, 0.5, design.catalog[m.type].state_dim) for m in design.modules]
        inputs = policy_inputs(design, states, np.array([0.1, -0.05, 0.2]))
        asym = PolicyRunner(net, manifest, design, mirror_average=ASYMMETRIC)
        same = PolicyRunner(net, manifest, design, mirror_average=not symmetric)
        assert asym.averages(design) is (not symmetric) and asym.for_design(design).mirror_average == ASYMMETRIC
        np.testing.assert_array_equal(np.concatenate(asym.act(inputs)), np.concatenate(same.act(inputs)))
    with pytest.raises(CheckpointError, match="'mirror_average' of true, false or 'asymmetric'"):
        PolicyRunner(net, {**manifest, "inference": {"mirror_average": "symmetric"}})
    assert main(["--policy", str(path), "--out", str(tmp_path / "out"), "--mirror-average-asymmetric",
                 "--designs", "lwllnw", "--workers", "1", "--quiet"]) == 0
    assert PolicyRunner.from_checkpoint(tmp_path / "out").mirror_average == ASYMMETRIC
    with pytest.raises(SystemExit):
        main(["--policy", str(path), "--out", str(tmp_path / "bad"), "--mirror-average",
              "--mirror-average-asymmetric"])
