"""Real PyBullet: every design builds and stands, signs follow the catalog's axes, runs are reproducible."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from modules_hw.catalog import STANCE_HEIGHT
from modules_hw.design import Design, all_designs
from sim_backend.env import ModularEnv, SimConfig, SimError
from sim_backend.urdf import UrdfError, design_urdf, design_urdf_path, link_frictions, module_links


def _run(env: ModularEnv, action: np.ndarray, steps: int) -> None:
    for _ in range(steps):
        env.step(action)


def _ground_parts(env: ModularEnv) -> dict[str, int]:
    """The limb links that are meant to touch the ground (those with a catalog friction entry): feet, wheels."""
    c, b = env.client, env.body_id
    links = {p.getJointInfo(b, i, physicsClientId=c)[12].decode(): i for i in range(p.getNumJoints(b, physicsClientId=c))}
    return {fr.link: links[fr.link] for fr in link_frictions(env.design) if fr.link in links}


def test_every_design_settles_upright_at_stance_height_on_all_its_feet_and_wheels() -> None:
    names = all_designs()
    assert len(names) == 144
    for name in names:
        with ModularEnv(Design.from_name(name)) as env:
            base = env.reset(seed=0)[0]
            assert not env.flipped, name
            assert base[2] == pytest.approx(STANCE_HEIGHT, abs=0.01), (name, base[2])
            assert abs(base[3]) < 0.05 and abs(base[4]) < 0.05, (name, base[3:5])
            assert np.all(np.isfinite(env.flat_state())), name
            assert env.flat_state().shape == (env.state_dim,)
            parts = _ground_parts(env)
            assert parts, name
            touching = {pt[3] for pt in p.getContactPoints(env.body_id, env.ground_id, physicsClientId=env.client)}
            assert touching == set(parts.values()), (name, sorted(n for n, i in parts.items() if i not in touching))


def test_urdf_masses_match_the_catalog() -> None:
    design = Design.from_name("lnwwnl")
    expected = 0.0
    for m in design.modules:
        mtype = design.catalog[m.type]
        expected += mtype.mass + sum(j.actuator.mass for j in mtype.joints) + mtype.geometry.get("wheel_mass", 0.0)
    with ModularEnv(design) as env:
        c, b = env.client, env.body_id
        total = sum(p.getDynamicsInfo(b, i, physicsClientId=c)[0] for i in range(-1, p.getNumJoints(b, physicsClientId=c)))
        assert total == pytest.approx(expected, rel=1e-6)
        chassis_inertia = p.getDynamicsInfo(b, -1, physicsClientId=c)[2]
        assert min(chassis_inertia) > 0  # a valid tensor (PyBullet zeroes invalid ones)
    assert design_urdf(design) == design_urdf(Design.from_name("lnwwnl"))
    assert design_urdf_path(design).read_text() == design_urdf(design)


def test_a_module_type_without_template_is_a_clear_error() -> None:
    from dataclasses import replace

    from modules_hw.catalog import LEG

    with pytest.raises(UrdfError, match="no simulation template"):
        module_links(replace(LEG, name="tentacle", letter="t"))


def _wheel_plan(design: Design, heading: float) -> tuple[dict[str, float], dict[str, float]]:
    """Steer angle and drive sign per wheel so that every wheel rolls along ``heading`` (body frame).

    A wheel rolls along its module +x rotated by the steer angle; module +x
    is at the port's mount yaw. Positive drive moves it along that direction.
    """
    body = design.catalog[design.root.type]
    steer, drive = {}, {}
    for m in design.modules[1:]:
        joints = {j.name: j for j in design.catalog[m.type].joints}
        if "drive" not in joints:
            continue
        yaw = body.ports[m.port - 1].yaw  # type: ignore[operator]
        s = math.remainder(heading - yaw, math.pi)  # roll along +-heading
        assert joints["steer"].lower - 1e-9 <= s <= joints["steer"].upper + 1e-9
        steer[f"{m.uid}.steer"] = s
        drive[f"{m.uid}.drive"] = math.copysign(1.0, math.cos(yaw + s - heading))
    return steer, drive


def _drive_along(env: ModularEnv, heading: float, seconds: float) -> np.ndarray:
    steer, drive = _wheel_plan(env.design, heading)
    names = env.joint_names
    start = env.base_state()
    for t in range(int(seconds / env.dt)):
        q = env.joint_state()[0]
        u = np.zeros(env.num_joints)
        for i, n in enumerate(names):
            if n in steer:
                u[i] = np.clip(4.0 * (steer[n] - q[i]), -1, 1)
            elif n in drive and t * env.dt > 1.0:  # steer first, then roll
                u[i] = drive[n]
        env.step(u)
    return env.base_state() - start


@pytest.mark.parametrize("heading", [0.0, math.pi, math.pi / 2, -math.pi / 2])
def test_driving_the_car_moves_the_body_the_way_its_wheels_point(heading: float) -> None:
    # sideways (+-y) needs the corner wheels steered toward each other (they pass, see the catalog)
    with ModularEnv(Design.from_name("wnwwnw")) as env:
        env.reset(seed=0)
        delta = _drive_along(env, heading, 3.0)
    along = delta[0] * math.cos(heading) + delta[1] * math.sin(heading)
    across = -delta[0] * math.sin(heading) + delta[1] * math.cos(heading)
    assert along > 0.2, delta[:6]
    assert abs(across) < 0.15 * along, delta[:6]
    assert abs(math.remainder(delta[5], 2 * math.pi)) < 0.15, delta[:6]


def test_all_drives_positive_at_steer_zero_turn_the_car_clockwise() -> None:
    design = Design.from_name("wnwwnw")
    with ModularEnv(design) as env:
        env.reset(seed=0)
        u = np.array([1.0 if n.endswith(".drive") else 0.0 for n in env.joint_names])
        _run(env, u, 24)
        base = env.base_state()
        gyro = env.body_gyro()
    wheel = design.catalog["wheel"]
    port = design.catalog["body"].ports[0]
    # each wheel centre sits arm_out outside its port; rolling at vmax tangentially (module +x is clockwise)
    r = math.hypot(*port.xyz[:2]) + wheel.geometry["arm_out"]
    expected = -wheel.joint("drive").vmax * wheel.geometry["radius"] / r
    assert base[11] == pytest.approx(expected, rel=0.25)
    assert gyro[2] == pytest.approx(base[11], abs=1e-6)
    assert math.hypot(base[0], base[1]) < 0.05


def test_the_hexapod_stands_on_its_feet() -> None:
    with ModularEnv(Design.from_name("llllll")) as env:
        env.reset(seed=0)
        _run(env, np.zeros(env.num_joints), 12)
        c, b = env.client, env.body_id
        assert env.base_state()[2] > 0.1
        links = {p.getJointInfo(b, i, physicsClientId=c)[12].decode(): i for i in range(p.getNumJoints(b, physicsClientId=c))}
        feet = {i for name, i in links.items() if name.endswith(".link2")}
        contacts = p.getContactPoints(b, env.ground_id, physicsClientId=c)
        assert {pt[3] for pt in contacts} == feet  # all six feet and nothing else touch the ground
        low = {i: p.getAABB(b, i, physicsClientId=c)[0][2] for i in [-1, *links.values()]}
        foot_low = max(low[i] for i in feet)
        assert foot_low < 0.01
        assert min(z for i, z in low.items() if i not in feet and z is not None) > foot_low + 0.05


def _rollout(env: ModularEnv, seed: int, steps: int = 25) -> np.ndarray:
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [env.flat_state()]
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, env.num_joints))
        out.append(env.flat_state())
    return np.array(out)


def test_same_seed_same_rollout_whatever_ran_before() -> None:
    design = Design.from_name("lwllwl")
    with ModularEnv(design, start_noise=True) as a, ModularEnv(design, start_noise=True) as b:
        first = _rollout(a, 3)
        other = _rollout(a, 4)
        again = _rollout(a, 3)
        fresh = _rollout(b, 3)
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, fresh)
    assert np.abs(first - other).max() > 1e-3  # start noise and actions differ per seed


def test_start_noise_moves_the_joints_off_nominal() -> None:
    with ModularEnv(Design.from_name("llllll"), start_noise=True) as env:
        env.reset(seed=1)
        q, dq, _ = env.joint_state()
        nominal = np.array([j.nominal for m in env.design.modules for j in env.design.catalog[m.type].joints])
    assert 0.05 < np.abs(q - nominal).max() < math.pi / 8 + 0.1
    assert np.abs(dq).max() > 0.01


def test_set_state_teleports_and_the_gyro_is_in_the_body_frame() -> None:
    with ModularEnv(Design.from_name("wnwwnw")) as env:
        states = env.reset(seed=0)
        base = states[0].copy()
        base[[0, 1, 2, 3, 5]] = [1.0, -2.0, 0.5, 0.5, 1.0]
        base[9:12] = [0.0, 0.0, 1.0]
        wheel = states[1].copy()
        wheel[0] = 0.3
        env.set_state([base, wheel, *states[2:]])
        np.testing.assert_allclose(env.module_states()[0], base, atol=1e-9)
        np.testing.assert_allclose(env.module_states()[1], wheel, atol=1e-9)
        # world rate (0, 0, 1) seen from a body rolled by 0.5 rad
        np.testing.assert_allclose(env.body_gyro(), [0.0, math.sin(0.5), math.cos(0.5)], atol=1e-6)


def test_flipped_terminates_and_the_time_limit_truncates() -> None:
    with ModularEnv(Design.from_name("wnwwnw"), time_limit=2) as env:
        states = env.reset(seed=0)
        first = env.step(np.zeros(env.num_joints))
        assert not first.terminated and not first.truncated
        assert first.info["torque"].shape == (env.num_joints,)
        base = states[0].copy()
        base[3] = 0.95 * math.pi
        env.set_state([base, *states[1:]])
        second = env.step(np.zeros(env.num_joints))
        assert second.terminated and second.truncated


def test_actions_are_clipped_and_checked() -> None:
    with ModularEnv(Design.from_name("wnwwnw")) as env:
        env.reset(seed=0)
        u = np.array([0, 5.0, 0, 5.0, 0, 5.0, 0, 5.0])
        _run(env, u, 6)
        dq = env.joint_state()[1]
        vmax = env.design.catalog["wheel"].joint("drive").vmax
        assert np.all(dq[1::2] <= vmax * 1.05) and np.all(dq[1::2] > 0.5 * vmax)
        with pytest.raises(SimError, match="8 entries"):
            env.step(np.zeros(3))
    assert env.dt == pytest.approx(1 / 12)


def _link_frame(env: ModularEnv, link: str) -> tuple[np.ndarray, np.ndarray]:
    c, b = env.client, env.body_id
    names = {p.getJointInfo(b, i, physicsClientId=c)[12].decode(): i for i in range(p.getNumJoints(b, physicsClientId=c))}
    state = p.getLinkState(b, names[link], computeForwardKinematics=True, physicsClientId=c)
    return np.array(state[4]), np.array(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)


def _pose_body(env: ModularEnv, joints: dict[str, float]) -> None:
    """Body at the origin, level, 1 m up; the named joints set, the others nominal."""
    states = env.module_states()
    base = np.zeros(12)
    base[2] = 1.0
    flat = np.concatenate([base, *states[1:]])
    for k, s in enumerate(env.state_slices[1:], start=1):
        mtype = env.design.catalog[env.design.modules[k].type]
        uid = env.design.modules[k].uid
        angles = [j for j in mtype.joints if not j.continuous]
        for a, j in enumerate(angles):
            flat[s.start + a] = joints.get(f"{uid}.{j.name}", j.nominal)
    env.set_state([flat[s] for s in env.state_slices])


def test_leg_kinematics_follow_the_catalog_conventions() -> None:
    design = Design.from_name("llllll")
    port = design.catalog["body"].ports[0]
    leg = design.catalog["leg"]
    l1, l2 = leg.geometry["link1"], leg.geometry["link2"]
    outward = np.array([math.cos(port.yaw + math.pi / 2), math.sin(port.yaw + math.pi / 2), 0.0])
    hip = np.array([*port.xyz[:2], port.xyz[2] + 1.0])

    def foot(**angles: float) -> np.ndarray:
        _pose_body(env, {f"p1.{k}": v for k, v in angles.items()})
        origin, rot = _link_frame(env, "p1.link2")
        return np.asarray(origin + rot @ np.array([l2, 0.0, 0.0]))

    with ModularEnv(design) as env:
        env.reset(seed=0)
        s, e = leg.joint("shoulder").nominal, leg.joint("elbow").nominal
        reach = hip + (l1 * math.cos(s) + l2 * math.cos(e - s)) * outward
        np.testing.assert_allclose(foot(), reach + [0, 0, l1 * math.sin(s) - l2 * math.sin(e - s)], atol=1e-6)
        # nominal stance: the foot sphere's bottom is STANCE_HEIGHT below the chassis origin (1 m up)
        assert foot()[2] - leg.geometry["foot_radius"] == pytest.approx(1.0 - STANCE_HEIGHT, abs=1e-6)
        assert foot(shoulder=0.5)[2] > foot()[2] + 0.1  # positive shoulder lifts the leg
        assert foot(elbow=2.0) @ outward < foot() @ outward - 0.1  # a larger elbow folds it back
        tangential = np.array([outward[1], -outward[0], 0.0])  # module +x
        assert foot(base=math.pi / 3) @ tangential > 0.1  # base < pi/2 swings it toward module +x


def test_wheel_axle_points_outward_and_positive_steer_turns_it_counterclockwise() -> None:
    design = Design.from_name("wnwwnw")
    with ModularEnv(design) as env:
        env.reset(seed=0)
        for m in design.modules[1:]:
            yaw = design.catalog["body"].ports[m.port - 1].yaw  # type: ignore[operator]
            for steer in (0.0, 0.5):
                _pose_body(env, {f"{m.uid}.steer": steer})
                _, rot = _link_frame(env, f"{m.uid}.wheel")
                axle = rot[:, 2]  # the drive axis: the wheel's z
                heading = yaw + math.pi / 2 + steer
                np.testing.assert_allclose(axle, [math.cos(heading), math.sin(heading), 0.0], atol=1e-6)


def _steered_toward_each_other_touch(design: Design, cfg: SimConfig | None = None) -> bool:
    with ModularEnv(design, config=cfg) as env:
        env.reset(seed=0)
        inward = 0.4  # p1 and p6 (30 and 330 degrees), p3 and p4, steered toward each other
        _pose_body(env, {"p1.steer": -inward, "p3.steer": inward, "p4.steer": -inward, "p6.steer": inward})
        p.performCollisionDetection(physicsClientId=env.client)
        return bool(p.getContactPoints(env.body_id, env.body_id, physicsClientId=env.client))


def test_neighbouring_wheels_pass_through_each_other_as_the_catalog_says() -> None:
    from dataclasses import replace
    from types import MappingProxyType

    from modules_hw.catalog import BODY, LEG, WHEEL, Catalog

    assert WHEEL.geometry["collide_with_other_modules"] == 0.0
    assert not _steered_toward_each_other_touch(Design.from_name("wnwwnw"))
    # the same wheels with the flag set collide: the filter follows the catalog, not the type name
    clashing = replace(WHEEL, geometry=MappingProxyType({**WHEEL.geometry, "collide_with_other_modules": 1.0}))
    catalog = Catalog((BODY, LEG, clashing))
    assert _steered_toward_each_other_touch(Design.from_name("wnwwnw", catalog))
    assert not _steered_toward_each_other_touch(Design.from_name("wnwwnw", catalog), SimConfig(self_collision=False))


def test_neighbouring_legs_still_collide() -> None:
    with ModularEnv(Design.from_name("llllll")) as env:
        env.reset(seed=0)
        _pose_body(env, {"p1.base": 5 * math.pi / 6, "p2.base": math.pi / 6})  # p1 and p2 swung toward each other
        p.performCollisionDetection(physicsClientId=env.client)
        assert p.getContactPoints(env.body_id, env.body_id, physicsClientId=env.client)


def test_random_actions_keep_the_physics_finite_and_bounded_on_every_training_design() -> None:
    from modules_hw.design import training_designs
    from sim_backend.rollouts import smooth_random_actions

    for name in training_designs():
        with ModularEnv(Design.from_name(name), start_noise=True) as env:
            env.reset(seed=7)
            for u in smooth_random_actions(np.random.default_rng(7), env.num_joints, T=30):
                result = env.step(u)
            state = env.flat_state()
            assert np.all(np.isfinite(state)), name
            base = env.base_state()
            assert np.abs(base[6:9]).max() < 3.0 and np.abs(base[9:12]).max() < 15.0, (name, base)
            q, dq, tau = env.joint_state()
            assert np.all(np.abs(dq) <= env.vmax * 1.5 + 0.5), (name, dq)
            assert np.all(np.abs(tau) <= env.force_limit + 1e-6), (name, tau)
            assert isinstance(result.terminated, bool)


def _loads_at_rest(name: str, config: SimConfig) -> tuple[dict[str, float], float]:
    """Ground loads [N] after the reset and 12 zero-command steps, and the robot's weight [N]."""
    with ModularEnv(Design.from_name(name), config=config) as env:
        env.reset(seed=0)
        _run(env, np.zeros(env.num_joints), 12)
        c, b = env.client, env.body_id
        mass = sum(p.getDynamicsInfo(b, i, physicsClientId=c)[0] for i in range(-1, p.getNumJoints(b, physicsClientId=c)))
        return env.ground_loads(), mass * config.gravity


def test_ground_loads_carry_the_robot_and_soft_contacts_share_them_out_evenly() -> None:
    """Rigid contacts leave a six-wheeler's load to the solver (bench/mirror_symmetry.py); soft ones spread it."""
    rigid, weight = _loads_at_rest("wwwwww", SimConfig())
    soft, _ = _loads_at_rest("wwwwww", SimConfig(contact_stiffness=3e4, contact_damping=300.0))
    wheels = {f"p{k}.wheel" for k in range(1, 7)}
    assert set(rigid) == set(soft) == wheels
    for loads in (rigid, soft):
        assert sum(loads.values()) == pytest.approx(weight, rel=0.05)
    # measured: rigid 1.1 to 52.6 N (rear-left 52.6, its mirror twin rear-right 2.2); soft 16.9 to 24.2 N
    assert max(rigid.values()) > 10 * min(rigid.values())
    assert max(soft.values()) < 2 * min(soft.values())
    with pytest.raises(SimError, match="contact_stiffness"):
        SimConfig(contact_stiffness=0.0)
    with pytest.raises(SimError, match="contact_damping"):
        SimConfig(contact_stiffness=1e4, contact_damping=-1.0)


def test_soft_contacts_keep_every_training_design_upright_at_stance_height() -> None:
    """Soft contacts sink the robot by under a millimetre (all 144 designs measured: at most 0.9 mm at 3e4 N/m)."""
    from modules_hw.design import training_designs

    for name in training_designs():
        with ModularEnv(Design.from_name(name), config=SimConfig(contact_stiffness=3e4)) as env:
            base = env.reset(seed=0)[0]
            assert not env.flipped, name
            assert base[2] == pytest.approx(STANCE_HEIGHT, abs=0.005), (name, base[2])
            assert abs(base[3]) < 0.05 and abs(base[4]) < 0.05, (name, base[3:5])


def test_velocity_gains_scale_each_joint_and_persist_across_resets() -> None:
    with ModularEnv(Design.from_name("wnwwnw")) as env:
        np.testing.assert_array_equal(env.velocity_gains, np.ones(8))
        u = np.array([0.0 if n.endswith(".steer") else 0.5 for n in env.joint_names])
        env.reset(seed=0)
        _run(env, u, 12)
        nominal = env.joint_state()[1][1::2]
        gains = np.array([1.0, 0.6, 1.0, 1.4, 1.0, 1.0, 1.0, 0.8])
        env.velocity_gains = gains
        env.reset(seed=0)  # the gains belong to the actuators: a reset keeps them
        np.testing.assert_array_equal(env.velocity_gains, gains)
        _run(env, u, 12)
        scaled = env.joint_state()[1][1::2]
        vmax = env.design.catalog["wheel"].joint("drive").vmax
        assert np.all(nominal > 0.4 * vmax)
        np.testing.assert_allclose(scaled / nominal, gains[1::2], rtol=0.1)
        with pytest.raises(SimError, match="8 entries"):
            env.velocity_gains = np.ones(3)
        with pytest.raises(SimError, match="finite and positive"):
            env.velocity_gains = np.array([1.0] * 7 + [0.0])
        with pytest.raises(SimError, match="finite and positive"):
            env.velocity_gains = np.array([1.0] * 7 + [np.nan])
        np.testing.assert_array_equal(env.velocity_gains, gains)  # a refused setting changes nothing
