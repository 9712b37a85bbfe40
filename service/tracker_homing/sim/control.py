"""The simulator's control over Zenoh: ``sim/goto``, ``sim/base``, ``sim/pivot`` and
``sim/truth`` of every tracker of a :class:`~.simulator.SimulatedCell` (``tracker-homing sim``
and the tests).

Each queryable goes through :func:`~tracker_homing.io.sessions.answering`: a malformed
payload is answered ``bad_request``, anything else that fails ``internal``, never silence.
"""

from __future__ import annotations

import zenoh

from ..contract.keys import TrackerKeys
from ..contract.payloads import quaternion_json, vector_json
from ..io.sessions import answering, reply_json
from .simulator import (
    SimulatedCell,
    SimulatedTracker,
    parse_base_json,
    parse_pivot_json,
    parse_pose_json,
)


def _payload(query: zenoh.Query, control: str) -> bytes:
    if query.payload is None:
        raise ValueError(f"sim/{control} needs a JSON payload")
    return query.payload.to_bytes()


def declare_sim_queryables(
    session: zenoh.Session, cell: SimulatedCell
) -> list[zenoh.Queryable[None]]:
    """Declare ``sim/goto``, ``sim/base``, ``sim/pivot`` and ``sim/truth`` for every tracker of
    ``cell``."""
    queryables: list[zenoh.Queryable[None]] = []
    for sim in cell.trackers.values():
        queryables += _declare_for(session, cell, sim)
    return queryables


def _declare_for(
    session: zenoh.Session, cell: SimulatedCell, sim: SimulatedTracker
) -> list[zenoh.Queryable[None]]:
    tracker = sim.tracker_id

    def goto(query: zenoh.Query) -> None:
        position, q = parse_pose_json(_payload(query, "goto"))
        sim.move_to(position, q)
        reply_json(
            query,
            {
                "ok": True,
                "tracker": tracker,
                "position": vector_json(position),
                "orientation": quaternion_json(q),
                "seq": sim.samples_sent,
            },
        )

    def base(query: zenoh.Query) -> None:
        offset = parse_base_json(_payload(query, "base"))
        seqs = cell.move_base(offset)
        reply_json(query, {"ok": True, "tracker": tracker, **offset.to_json(), "seq": seqs})

    def truth(query: zenoh.Query) -> None:
        doc = {"ok": True, "tracker": tracker, **sim.truth.to_json()}
        reply_json(query, {**doc, "base_offset": cell.base.offset.to_json()})

    def pivot(query: zenoh.Query) -> None:
        doc = parse_pivot_json(query.payload.to_bytes() if query.payload is not None else b"{}")
        sim.wobble(doc["tilt_deg"], doc["period_s"])
        position, _q = sim.commanded
        tip = sim.tip_offset_m
        reply_json(
            query,
            {
                "ok": True,
                "tracker": tracker,
                **doc,
                "position": vector_json(position),
                "tip_offset_m": None if tip is None else vector_json(tip),
                "seq": sim.samples_sent,
            },
        )

    handlers = {"goto": goto, "base": base, "truth": truth, "pivot": pivot}
    return [
        session.declare_queryable(
            TrackerKeys(sim.prefix, tracker).sim(control),
            answering(fn, tracker=tracker, command=f"sim {control}", refusals=(ValueError,)),
        )
        for control, fn in handlers.items()
    ]
