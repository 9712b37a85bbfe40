"""Over a thousand malformed raw payloads while a good stream flows: counted, never fatal.

The test services publish ``homed`` with congestion control BLOCK (``ServiceProcess``), so
that "every good sample is published" can be checked exactly (DROP may drop under load).
"""

from __future__ import annotations

import random
from collections import Counter
from pathlib import Path

import orjson

from support.service import rss_bytes, served
from support.sessions import wait_until

GOOD = {
    "position": {"x": 0.1, "y": 0.2, "z": 0.3},
    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
}
POS = GOOD["position"]
QUAT = GOOD["orientation"]
ROUNDS = 30  # rounds of every variant below (35 each) and a 1 MB payload every third
WARM_UP, MEASURED = 2, 2  # load rounds before and between the two RSS readings
BIG = 1_000_000
RSS_BOUND = 20 * 1024 * 1024  # bytes: a resource bound, not a timing one


def _json(doc: object) -> bytes:
    return orjson.dumps(doc)


def _variants(rng: random.Random) -> list[tuple[str, bytes]]:
    """One malformed payload per (reason, shape); random parts drawn from ``rng``."""
    garbage = b"\xff" + rng.randbytes(rng.randrange(1, 200))
    nan_text = (
        b'{"position": {"x": NaN, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}'
    )
    return [
        ("not_json", garbage),
        ("not_json", b""),
        ("not_json", b'{"position": {"x": 1'),
        ("not_json", b"\x00\x01\x02 binary"),
        ("not_object", b"[1, 2, 3]"),
        ("not_object", b'"pose"'),
        ("not_object", b"null"),
        ("not_object", b"42"),
        ("bad_position", _json({"orientation": QUAT})),
        ("bad_position", _json({"position": [0.1, 0.2, 0.3], "orientation": QUAT})),
        ("bad_position", _json({"position": {"x": "0.1", "y": 0, "z": 0}, "orientation": QUAT})),
        ("bad_position", _json({"position": {"x": 0.1, "y": 0.2}, "orientation": QUAT})),
        ("bad_position", _json({"position": {"x": True, "y": 0, "z": 0}, "orientation": QUAT})),
        ("bad_orientation", _json({"position": POS})),
        ("bad_orientation", _json({**GOOD, "rotmat": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]})),
        ("bad_orientation", _json({"position": POS, "orientation": {"x": 0, "y": 0, "z": 0}})),
        ("bad_orientation", _json({"position": POS, "orientation": [0, 0, 0, 1]})),
        ("bad_orientation", _json({"position": POS, "rotmat": [[1, 0, 0], [0, 1, 0]]})),
        ("bad_orientation", _json({"position": POS, "rotmat": [[1, 0, 0], [0, 1, 0], [0, 0]]})),
        ("non_finite", nan_text),
        ("non_finite", nan_text.replace(b"NaN", b"Infinity")),
        ("non_finite", nan_text.replace(b"NaN", b"-1e999")),
        ("bad_quaternion_norm", _json({"position": POS, "orientation": dict.fromkeys("xyzw", 0)})),
        ("bad_quaternion_norm", _json({"position": POS, "orientation": {**QUAT, "w": 2.0}})),
        ("bad_quaternion_norm", _json({"position": POS, "orientation": {**QUAT, "w": 0.99}})),
        ("not_rotation", _json({"position": POS, "rotmat": [[2, 0, 0], [0, 2, 0], [0, 0, 2]]})),
        ("not_rotation", _json({"position": POS, "rotmat": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]})),
        (
            "not_rotation",
            _json(
                {"position": POS, "rotmat": [[rng.random() for _ in range(3)] for _ in range(3)]}
            ),
        ),
        ("not_rotation", _json({"position": POS, "rotmat": [[0] * 3] * 3})),
        ("bad_stamp", _json({**GOOD, "stamp": "now"})),
        ("bad_stamp", _json({**GOOD, "stamp": [1.0]})),
        ("bad_seq", _json({**GOOD, "seq": -1})),
        ("bad_seq", _json({**GOOD, "seq": 1.5})),
        ("bad_seq", _json({**GOOD, "seq": "7"})),
        ("bad_seq", _json(GOOD)[:-1] + b', "seq": 18446744073709551616}'),  # 2**64
    ]


def _big() -> tuple[str, bytes]:
    """A valid sample padded with whitespace to 1 MB: refused for its size alone."""
    sample = _json(GOOD)
    return "too_large", sample[:-1] + b" " * (BIG - len(sample)) + b"}"


def test_malformed_payloads_are_counted_while_good_samples_flow(tmp_path: Path) -> None:
    rng = random.Random(7)
    with served(tmp_path) as cell:
        pid = cell.service.proc.pid if cell.service.proc else 0
        sent: Counter[str] = Counter()

        def send(batch: list[tuple[str, bytes]]) -> None:
            rng.shuffle(batch)
            cell.publish_raw([payload for _, payload in batch])
            sent.update(reason for reason, _ in batch)

        def counted() -> bool:
            rejected: int = cell.status()["samples"]["rejected"]
            return rejected == sum(sent.values())

        def load_round() -> None:
            for i in range(ROUNDS):
                send([*_variants(rng), *([_big()] if i % 3 == 0 else [])])

        # Warm-up with the same load first: the service's RSS grows once by up to ~20 MB
        # (glibc raises its mmap threshold after the first 1 MB buffer is freed, and
        # later ones stay in the arenas of the Zenoh threads that touched them), then
        # stays flat; a leak would grow it by every round.
        for _ in range(WARM_UP):
            load_round()
        wait_until(counted, 30, 0.05, "the warm-up to be counted")
        rss_before = rss_bytes(pid)

        first_seq = cell.sim.samples_sent
        homed_mark = cell.homed["vive1"].mark()
        for _ in range(MEASURED):
            load_round()
        wait_until(counted, 30, 0.05, "every malformed payload to be counted")
        rss_after = rss_bytes(pid)
        last_seq = cell.sim.samples_sent
        cell.homed_after(1, last_seq)  # good samples still flow after the burst
        cell.sim.pause()

        total = sum(sent.values())
        print(
            f"{total} malformed payloads, {last_seq - first_seq} good samples meanwhile; "
            f"RSS {rss_before / 2**20:.1f} -> {rss_after / 2**20:.1f} MiB "
            f"({(rss_after - rss_before) / 2**20:+.2f} MiB)"
        )
        assert last_seq > first_seq, "no good sample flowed meanwhile"
        assert total - sent["too_large"] >= 4000 and sent["too_large"] >= 40
        assert rss_after - rss_before < RSS_BOUND

        end = cell.sim.samples_sent
        status = wait_until(
            lambda: (s := cell.status())["samples"]["accepted"] == end and s,
            15,
            0.05,
            "every good sample to be accepted",
        )
        assert status["samples"]["rejected_by_reason"] == dict(sent)
        assert status["samples"]["rejected"] == total
        # Every good sample sent while the malformed ones went in came out on homed.
        seqs = {
            d["seq"]
            for d in (orjson.loads(i.payload) for i in cell.homed["vive1"].items()[-100_000:])
            if first_seq <= d["seq"] < last_seq
        }
        assert cell.homed["vive1"].count > homed_mark
        assert seqs == set(range(first_seq, last_seq))
        assert cell.service.proc is not None and cell.service.proc.poll() is None
        assert not [line for line in cell.service.lines if "Traceback" in line or "ERROR" in line]
