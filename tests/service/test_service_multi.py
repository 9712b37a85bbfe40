"""Two trackers in one service process: separate state, status, files and tokens."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from support.service import TEACH_POINTS, TEACH_ROTATIONS, served
from support.sessions import Collector

N = 30


def test_two_trackers_do_not_disturb_each_other(tmp_path: Path) -> None:
    with served(tmp_path, ["--avg-samples", str(N)], trackers=("a", "b")) as cell:
        alive = Collector(cell.session, "tracker/*/alive", liveliness=True)
        alive.wait_for(2)
        assert {s.key for s in alive.items()} == {"tracker/a/alive", "tracker/b/alive"}
        assert cell.sims["a"].truth != cell.sims["b"].truth

        b_status = cell.status("b")
        b_mark = cell.statuses["b"].mark()
        cell.home("a")
        status_a = cell.status("a")
        assert status_a["home_done"] is True and status_a["calibration_path"].endswith("a.json")

        # b: nothing changed, it still serves its raw pose, and published no status change.
        status_b = cell.status("b")
        for key in ("home_done", "zero_done", "teach_point_order", "last_result", "last_error"):
            assert status_b[key] == b_status[key], key
        assert status_b["home_done"] is False and status_b["calibration_path"].endswith("b.json")
        assert all(
            s["home_done"] is False
            for s in (json.loads(i.payload) for i in cell.statuses["b"].items()[b_mark:])
        )
        cell.sims["b"].pause()
        payloads = cell.draw(20, "b")
        for doc, payload in zip(cell.burst(payloads, "b"), payloads, strict=True):
            sent = json.loads(payload)
            assert doc["tracker"] == "b" and doc["frame"] == "raw"
            assert [doc["position"][k] for k in "xyz"] == [sent["position"][k] for k in "xyz"]
        assert (tmp_path / "a.json").exists() and not (tmp_path / "b.json").exists()

        # A teach held on b (paused, no samples) neither makes a busy nor eats a's samples.
        a_file = (tmp_path / "a.json").read_text()
        with ThreadPoolExecutor(1) as pool:
            mark = cell.statuses["b"].mark()
            held = pool.submit(cell.command, "teach", "", "b")
            cell.wait_pending("b", start=mark)
            assert cell.teach_at(TEACH_POINTS[0], tracker="a")["point"] == 1  # a new sequence
            assert cell.status("b")["pending"]["collected"] == 0
            cell.sims["b"].resume()
            ok, reply = held.result(timeout=15)
            assert ok is True and reply["tracker"] == "b" and reply["point"] == 1, reply
        for p, q in zip(TEACH_POINTS[1:], TEACH_ROTATIONS[1:], strict=True):
            cell.teach_at(p, q, tracker="b")
        assert cell.status("b")["home_done"] is True
        status_a = cell.status("a")
        assert status_a["home_done"] is True and status_a["teach_point_order"] == 1
        file_a, file_b = (json.loads((tmp_path / f"{t}.json").read_text()) for t in "ab")
        assert file_a["tracker"] == "a" and file_b["tracker"] == "b"
        assert (tmp_path / "a.json").read_text() == a_file, "teaching b rewrote a's file"
        # Each file holds its own simulator's frame (R_bc within a few mrad of the truth).
        for tracker, doc in (("a", file_a), ("b", file_b)):
            truth = np.array(cell.sims[tracker].truth.r_bc)
            assert np.allclose(doc["homing"]["r_bc"], truth, atol=5e-3), tracker
        assert not np.allclose(file_a["homing"]["r_bc"], file_b["homing"]["r_bc"], atol=0.1)
        assert cell.calibration("a")["homing"] == file_a["homing"]
        alive.close()
