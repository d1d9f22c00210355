"""Descriptors: strict validation of what modules announce (untrusted input)."""

from __future__ import annotations

import json

import pytest

from modules_hw.agent import descriptors_for
from modules_hw.descriptor import MAX_DESCRIPTOR_BYTES, Descriptor, DescriptorError
from modules_hw.design import Design

LEG = {"uid": "leg-3f2a", "type": "leg", "robot": "r1", "parent": "body-01", "port": 1,
       "transport": {"can": {"bus": "can0", "node_ids": [3, 4, 5]}}, "firmware": "0.1.0"}
BODY = {"uid": "body-01", "type": "body", "robot": "r1", "parent": None, "port": None,
        "transport": {"can": {"bus": "can0", "imu_node_id": 63}}, "firmware": "0.1.0"}


def test_round_trip_of_leg_and_body() -> None:
    for data in (LEG, BODY):
        desc = Descriptor.decode(json.dumps(data))
        assert desc.to_json() == data
        assert Descriptor.decode(desc.encode()) == desc
    node = Descriptor.decode(json.dumps(LEG)).node()
    assert (node.uid, node.type, node.parent, node.port) == ("leg-3f2a", "leg", "body-01", 1)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"uid": "a/b"}, "uid"),
        ({"uid": "*"}, "uid"),
        ({"uid": ""}, "uid"),
        ({"type": "tentacle"}, "type"),
        ({"type": 3}, "type"),
        ({"robot": None}, "robot"),
        ({"parent": None}, "parent"),
        ({"port": 0}, "port"),
        ({"port": True}, "port"),
        ({"port": "1"}, "port"),
        ({"firmware": 1}, "firmware"),
        ({"transport": []}, "transport"),
        ({"transport": {"can": {"node_ids": [{"x": 1}]}}}, "transport.can.node_ids[0]"),
        ({"transport": {"a": {"b": {"c": {"d": 1}}}}}, "transport.a.b.c.d"),
        ({"extra": 1}, "extra"),
    ],
)
def test_each_bad_field_is_named(change: dict[str, object], field: str) -> None:
    with pytest.raises(DescriptorError) as info:
        Descriptor.from_json({**LEG, **change})
    assert info.value.field == field
    assert field.split(".")[0].split("[")[0] in str(info.value)


def test_root_must_not_have_a_parent() -> None:
    with pytest.raises(DescriptorError) as info:
        Descriptor.from_json({**BODY, "parent": "x", "port": 2})
    assert info.value.field == "parent"


@pytest.mark.parametrize("payload", [b"{not json", b"[1, 2]", b"\xff\xfe", b"null"])
def test_malformed_payloads(payload: bytes) -> None:
    with pytest.raises(DescriptorError) as info:
        Descriptor.decode(payload)
    assert info.value.field == "<payload>"


def test_oversized_payload_is_refused_before_parsing() -> None:
    big = json.dumps({**LEG, "firmware": "x" * MAX_DESCRIPTOR_BYTES}).encode()
    with pytest.raises(DescriptorError, match="exceeds the limit"):
        Descriptor.decode(big)


def test_non_finite_transport_value() -> None:
    with pytest.raises(DescriptorError) as info:
        Descriptor.decode('{"uid": "a", "type": "leg", "robot": "r1", "parent": "b", "port": 1,'
                          ' "transport": {"can": {"gain": NaN}}}')
    assert info.value.field == "transport.can.gain"


def test_emulated_descriptors_number_can_nodes_per_joint() -> None:
    descs = descriptors_for(Design.from_name("lnwwnl"), "r1")
    assert [d.uid for d in descs] == ["body", "leg-p1", "wheel-p3", "wheel-p4", "leg-p6"]
    ids = [n for d in descs for n in d.transport["can"].get("node_ids", [])]
    assert ids == list(range(1, 11))
    assert descs[0].transport["can"]["imu_node_id"] == 63
    for d in descs:
        assert Descriptor.decode(d.encode()) == d
