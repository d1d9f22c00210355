"""Module agents over real Zenoh: token, info queryable, unplug and plug."""

from __future__ import annotations

import json
import queue

import pytest
import zenoh
from test_discovery import endpoint  # noqa: F401

from modules_hw.agent import EmulatedModules, descriptors_for, info_key, token_key
from modules_hw.descriptor import Descriptor
from modules_hw.design import Design
from robotd.zenoh_config import client_config


def _router(at: str) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps([at]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def test_agents_announce_answer_and_leave(endpoint: str) -> None:  # noqa: F811
    design = Design.from_name("lnwwnl")
    with _router(endpoint) as router:
        tokens: queue.Queue[tuple[str, bool]] = queue.Queue()
        router.liveliness().declare_subscriber(
            token_key("r1", "*"), lambda s: tokens.put((str(s.key_expr), s.kind == zenoh.SampleKind.PUT)))
        modules = EmulatedModules(descriptors_for(design, "r1"), lambda: client_config([endpoint], lease_ms=500))
        with modules:
            seen = {tokens.get(timeout=5) for _ in range(5)}
            assert seen == {(token_key("r1", d), True) for d in modules.descriptors}
            replies = list(router.get(info_key("r1", "wheel-p3"), timeout=2.0))
            assert len(replies) == 1 and replies[0].ok is not None
            assert str(replies[0].ok.key_expr) == info_key("r1", "wheel-p3"), "replies on its own concrete key"
            desc = Descriptor.decode(replies[0].ok.payload.to_bytes())
            assert (desc.type, desc.parent, desc.port) == ("wheel", "body", 3)
            modules.unplug("wheel-p3")
            modules.unplug("wheel-p3")  # idempotent
            assert tokens.get(timeout=5) == (token_key("r1", "wheel-p3"), False)
            assert not [r for r in router.get(info_key("r1", "wheel-p3"), timeout=0.5) if r.ok is not None]
            modules.plug("wheel-p3")
            assert tokens.get(timeout=5) == (token_key("r1", "wheel-p3"), True)
            assert modules.uid_on_port(6) == "leg-p6"
            with pytest.raises(KeyError, match="no module on port 2"):
                modules.uid_on_port(2)
        assert modules.plugged == []
