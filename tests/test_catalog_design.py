"""Unit tests: the module catalog and design graphs."""

from __future__ import annotations

import math

import pytest

from modules_hw.catalog import DEFAULT_CATALOG as CAT
from modules_hw.catalog import UnknownModuleType
from modules_hw.design import (
    TRAINING_DESIGNS,
    Design,
    DesignError,
    ModuleNode,
    all_designs,
    design_set,
    transfer_designs,
)


def test_catalog_numbers_from_paper() -> None:
    body, leg, wheel = CAT["body"], CAT["leg"], CAT["wheel"]
    assert (body.state_dim, leg.state_dim, wheel.state_dim) == (12, 6, 3)
    assert (body.action_dim, leg.action_dim, wheel.action_dim) == (0, 3, 2)
    assert body.num_ports == 6 and body.mass == 3.4
    assert [j.actuator.name for j in leg.joints] == ["X8-9", "X8-16", "X5-9"]
    assert leg.joint("base").lower == pytest.approx(math.pi / 6)
    assert leg.joint("elbow").upper == pytest.approx(2.356)
    assert wheel.joint("steer").effort == 13.0 and wheel.joint("drive").vmax == 3.14
    assert wheel.joint("drive").sim_force == pytest.approx(16.0)
    assert wheel.state_fields == ("steer.q", "steer.dq", "drive.dq")


def test_body_ports_on_hexagon() -> None:
    p1 = CAT["body"].ports[0]
    assert p1.xyz[0] == pytest.approx(0.176 * math.cos(math.radians(30)))
    assert p1.xyz[1] == pytest.approx(0.176 * math.sin(math.radians(30)))
    assert p1.xyz[2] == pytest.approx(0.0095)
    # mounted yaw = port angle - 90 deg, so the module's +y points outward
    assert [round(math.degrees(p.yaw)) for p in CAT["body"].ports] == [-60, 0, 60, 120, 180, 240]


def test_unknown_type_message_names_it() -> None:
    with pytest.raises(UnknownModuleType, match="tentacle"):
        CAT["tentacle"]


def test_design_sets_match_paper() -> None:
    assert len(all_designs()) == 144
    assert len(set(all_designs())) == 144
    assert len(transfer_designs()) == 132
    assert set(TRAINING_DESIGNS) <= set(all_designs())
    symmetric = [d for d in all_designs() if Design.from_name(d).is_symmetric()]
    assert sorted(symmetric) == sorted(TRAINING_DESIGNS)
    assert design_set("train") == list(TRAINING_DESIGNS)


def test_name_round_trip_and_json() -> None:
    for name in all_designs():
        d = Design.from_name(name)
        assert d.name == name
        assert Design.from_json(d.to_json()).name == name
    car = Design.from_name("wnwwnw")
    assert len(car.modules) == 5 and car.num_joints == 8
    assert (car.count("wheel"), car.count("leg"), car.count("body")) == (4, 0, 1)
    for name in all_designs():
        assert Design.from_name(name).count("leg") == name.count("l")
    assert car.joint_names()[:2] == ["p1.steer", "p1.drive"]


def test_mirror() -> None:
    assert Design.from_name("lwwnnl").mirror().name == "lnnwwl"
    assert Design.from_name("lnwwnl").mirror().name == "lnwwnl"


def test_module_order_is_canonical() -> None:
    mods = [
        ModuleNode("b", "body"),
        ModuleNode("x", "wheel", "b", 4),
        ModuleNode("a", "leg", "b", 1),
    ]
    d1 = Design.from_modules(mods)
    d2 = Design.from_modules(list(reversed(mods)))
    assert d1.modules == d2.modules
    assert [m.uid for m in d1.modules] == ["b", "a", "x"]
    assert d1.name == "lnnwnn"


@pytest.mark.parametrize(
    ("mods", "match"),
    [
        ([ModuleNode("b", "body"), ModuleNode("x", "tentacle", "b", 1)], "unknown module type 'tentacle'"),
        ([ModuleNode("b", "body"), ModuleNode("x", "leg", "b", 7)], "port 7 out of range"),
        ([ModuleNode("b", "body"), ModuleNode("x", "leg", "b", 2), ModuleNode("y", "leg", "b", 2)], "both claim port 2"),
        ([ModuleNode("b", "body"), ModuleNode("x", "leg", "ghost", 1)], "unknown module 'ghost'"),
        ([ModuleNode("b", "body"), ModuleNode("b2", "body")], "exactly one root"),
        ([ModuleNode("b", "body"), ModuleNode("x", "leg", "b", 1), ModuleNode("x", "leg", "b", 2)], "share uid"),
        ([ModuleNode("b", "body"), ModuleNode("x", "leg", "y", 2), ModuleNode("y", "leg", "x", 2)], "out of range"),
    ],
)
def test_invalid_designs_are_rejected(mods: list[ModuleNode], match: str) -> None:
    with pytest.raises(DesignError, match=match):
        Design.from_modules(mods)


def test_bad_names() -> None:
    with pytest.raises(DesignError, match="6 letters"):
        Design.from_name("llll")
    with pytest.raises(DesignError, match="unknown letter 'x' on port 3"):
        Design.from_name("llxlll")
    with pytest.raises(DesignError, match="not a number"):
        Design.from_json('{"type": "body", "children": {"one": {"type": "leg"}}}')


def test_leg_nominal_stance_holds_the_body_at_the_wheels_ride_height() -> None:
    from modules_hw.catalog import PORT_HEIGHT, STANCE_HEIGHT, stance_shoulder, wheel_ride_height

    leg, wheel = CAT["leg"], CAT["wheel"]
    g = leg.geometry
    assert wheel_ride_height(wheel.geometry) == pytest.approx(0.23)
    assert STANCE_HEIGHT == pytest.approx(0.23)
    s, e = leg.joint("shoulder").nominal, leg.joint("elbow").nominal
    assert leg.joint("shoulder").lower < s < leg.joint("shoulder").upper
    # the foot sphere's bottom, relative to the chassis origin (positive shoulder lifts link 1)
    foot = PORT_HEIGHT + g["link1"] * math.sin(s) - g["link2"] * math.sin(e - s) - g["foot_radius"]
    assert -foot == pytest.approx(STANCE_HEIGHT, abs=1e-9)
    # shoulder 0 stands taller (0.2855 m): solving for that height gives 0 back
    assert stance_shoulder(g, 0.2855, math.pi / 2) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="cannot hold the body"):
        stance_shoulder(g, 1.0, math.pi / 2)
