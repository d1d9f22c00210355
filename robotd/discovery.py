"""Discovery: the design graph from module announcements over Zenoh.

A liveliness subscriber (with history, so modules that were there before
the daemon are found) sees tokens ``robotd/<robot>/module/<uid>`` come and
go. Its callback only puts a :class:`TokenChange` into the daemon's inbox.
The daemon's loop thread hands inbox items to :meth:`Discovery.handle`,
which issues a ``get`` on ``.../<uid>/info`` for a new token; replies and
the end of the query arrive in the inbox too (:class:`InfoReply`,
:class:`QueryDone`).

Every descriptor is untrusted and validated: malformed JSON, unknown type,
wrong robot, a uid that does not match its token, a port already taken, an
oversized payload or no answer at all are rejected with an event saying
why. A module whose parent is not (yet) present waits, outside the design,
until the parent arrives.
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass, field
from typing import Any

import zenoh

from modules_hw.agent import info_key, token_key
from modules_hw.catalog import DEFAULT_CATALOG, Catalog
from modules_hw.descriptor import MAX_DESCRIPTOR_BYTES, UID_PATTERN, Descriptor, DescriptorError
from modules_hw.design import Design, DesignError
from robotd.control import Event

__all__ = ["TokenChange", "InfoReply", "QueryDone", "Discovery"]


@dataclass(frozen=True)
class TokenChange:
    """A module's liveliness token appeared (``joined``) or went."""

    key: str
    joined: bool
    at: float = field(default_factory=time.monotonic)


@dataclass(frozen=True)
class InfoReply:
    """One reply to an info query: a payload, or the replier's error text."""

    uid: str
    payload: bytes | None
    error: str | None = None


@dataclass(frozen=True)
class QueryDone:
    """An info query finished (all replies in, or timed out)."""

    uid: str


class Discovery:
    """Tracks announced modules and builds the current design; see the module docstring."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        inbox: queue.SimpleQueue[Any],
        *,
        catalog: Catalog = DEFAULT_CATALOG,
        query_timeout: float = 0.5,
    ) -> None:
        self.session, self.robot, self.inbox = session, robot, inbox
        self.catalog, self.query_timeout = catalog, query_timeout
        self.modules: dict[str, Descriptor] = {}
        """Accepted modules by uid (some may wait for their parent)."""
        self.joined_at: dict[str, float] = {}
        """When each present token appeared (monotonic) [s]."""
        self._blocked: dict[str, Descriptor] = {}
        """Valid modules refused because their port (or the root) was taken; retried when a module leaves."""
        self._pending: dict[str, bool] = {}
        """uid -> has a reply been handled, for queries in flight."""
        self._prefix = token_key(robot, "")
        self._subscriber: Any = None

    def start(self) -> None:
        """Declare the liveliness subscriber (history on)."""
        inbox = self.inbox

        def on_token(sample: zenoh.Sample) -> None:
            inbox.put(TokenChange(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        self._subscriber = self.session.liveliness().declare_subscriber(
            token_key(self.robot, "*"), on_token, history=True
        )

    def close(self) -> None:
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None

    @property
    def busy(self) -> bool:
        """True while info queries are in flight (the design may be about to change)."""
        return bool(self._pending)

    # -- inbox items ----------------------------------------------------------------

    def handle(self, item: object) -> list[Event]:
        """Process one inbox item; return the events it caused (never raises on bad input)."""
        if isinstance(item, TokenChange):
            return self._token(item)
        if isinstance(item, InfoReply):
            return self._reply(item)
        if isinstance(item, QueryDone):
            return self._done(item)
        raise TypeError(f"discovery cannot handle {item!r}")

    def _token(self, change: TokenChange) -> list[Event]:
        uid = change.key[len(self._prefix):] if change.key.startswith(self._prefix) else ""
        if not UID_PATTERN.match(uid):
            return [_reject(uid or change.key, f"token key {change.key!r} does not end in a valid uid")]
        if not change.joined:
            self.joined_at.pop(uid, None)
            self._pending.pop(uid, None)
            self._blocked.pop(uid, None)
            gone = self.modules.pop(uid, None)
            if gone is None:
                return []
            left = Event("module_left", f"module {uid} ({gone.type}) left", "WARN", {"uid": uid})
            return [left, *self._retry_blocked()]
        self.joined_at[uid] = change.at
        if uid not in self._pending:
            self._pending[uid] = False
            self._query(uid)
        return []

    def _query(self, uid: str) -> None:
        inbox = self.inbox

        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok
            if ok is not None:
                inbox.put(InfoReply(uid, ok.payload.to_bytes()))
            else:
                err = reply.err
                inbox.put(InfoReply(uid, None, err.payload.to_string() if err is not None else "no reply"))

        def on_done() -> None:
            inbox.put(QueryDone(uid))

        self.session.get(
            info_key(self.robot, uid), zenoh.handlers.Callback(on_reply, on_done), timeout=self.query_timeout
        )

    def _reply(self, reply: InfoReply) -> list[Event]:
        if self._pending.get(reply.uid, True):
            return []  # token gone meanwhile, or a second reply: the first one counts
        self._pending[reply.uid] = True
        if reply.payload is None:
            return [_reject(reply.uid, f"info query failed: {reply.error}")]
        if len(reply.payload) > MAX_DESCRIPTOR_BYTES:
            return [_reject(reply.uid, f"descriptor of {len(reply.payload)} bytes exceeds {MAX_DESCRIPTOR_BYTES}")]
        try:
            desc = Descriptor.decode(reply.payload, self.catalog)
        except DescriptorError as exc:
            return [_reject(reply.uid, str(exc), field=exc.field)]
        problem = self._check(reply.uid, desc)
        if problem:
            if desc.uid == reply.uid and desc.robot == self.robot and "taken" in problem:
                self._blocked[desc.uid] = desc  # e.g. plugged in before the old module's lease ran out
            return [_reject(reply.uid, problem)]
        return [self._admit(desc)]

    def _retry_blocked(self) -> list[Event]:
        events = []
        for uid, desc in list(self._blocked.items()):
            if self._check(uid, desc) is None:
                del self._blocked[uid]
                events.append(self._admit(desc))
        return events

    def _admit(self, desc: Descriptor) -> Event:
        self.modules[desc.uid] = desc
        where = f"port {desc.port} of {desc.parent}" if desc.parent else "root"
        return Event("module_joined", f"module {desc.uid} ({desc.type}) joined on {where}", "INFO",
                     {"uid": desc.uid, "type": desc.type, "parent": desc.parent, "port": desc.port})

    def _done(self, done: QueryDone) -> list[Event]:
        answered = self._pending.pop(done.uid, None)
        if answered is False:
            return [_reject(done.uid, f"no descriptor on {info_key(self.robot, done.uid)} "
                                      f"within {self.query_timeout:.1f} s")]
        return []

    def _check(self, uid: str, desc: Descriptor) -> str | None:
        """Why ``desc`` cannot join the current modules, or None."""
        if desc.uid != uid:
            return f"descriptor uid {desc.uid!r} does not match its token uid {uid!r}"
        if desc.robot != self.robot:
            return f"descriptor is for robot {desc.robot!r}, this daemon drives {self.robot!r}"
        for other in self.modules.values():
            if desc.parent is None and other.parent is None:
                return f"a second root module: the root is already taken by {other.uid!r} ({other.type})"
            if desc.parent is not None and (other.parent, other.port) == (desc.parent, desc.port):
                return f"port {desc.port} of {desc.parent!r} is already taken by {other.uid!r}"
        connected = _reachable([*self.modules.values(), desc])
        if desc not in connected:
            return None  # waits, outside the design, until its parent arrives
        try:
            Design.from_modules([d.node() for d in connected], self.catalog)
        except DesignError as exc:
            return f"does not fit the design: {exc}"
        return None

    # -- the design -----------------------------------------------------------------

    def design(self) -> tuple[Design | None, dict[str, Any]]:
        """The design of the modules connected to the body, and their transports by uid."""
        mods = _reachable(list(self.modules.values()))
        if not mods:
            return None, {}
        design = Design.from_modules([d.node() for d in mods], self.catalog)
        return design, {d.uid: dict(d.transport) for d in mods}


def _reachable(descs: list[Descriptor]) -> list[Descriptor]:
    """The descriptors connected to the (single) root; empty without a root."""
    roots = [d for d in descs if d.parent is None]
    if len(roots) != 1:
        return []
    keep = {roots[0].uid}
    grew = True
    while grew:
        grew = False
        for d in descs:
            if d.uid not in keep and d.parent in keep:
                keep.add(d.uid)
                grew = True
    return [d for d in descs if d.uid in keep]


def _reject(uid: str, reason: str, **data: Any) -> Event:
    return Event("module_rejected", f"module {uid!r} rejected: {reason}", "WARN", {"uid": uid, **data})
