"""The service in client mode behind a separate router process, and across a router restart."""

from __future__ import annotations

import math
from pathlib import Path

from scipy.spatial.transform import Rotation

from support.service import (
    TEACH_POINTS,
    TEACH_ROTATIONS,
    ServiceProcess,
    assert_pose,
    open_cell,
    pose_check,
    scipy_rotation,
    taught_frame_sigma_rad,
)
from support.sessions import Collector, RouterProcess

N, K = 50, 200
NOISE_MM, NOISE_DEG = 0.3, 0.05


def test_routed_sequence_survives_a_router_restart(tmp_path: Path) -> None:
    with RouterProcess() as router:
        service = ServiceProcess(
            tmp_path,
            ["--avg-samples", str(N), "--mode", "client", "--connect", router.endpoint],
            listen=False,
        )
        assert "--listen" not in service.command_line()
        with service, open_cell(service, router.endpoint) as cell:
            alive = Collector(cell.session, cell.keys().alive, liveliness=True)
            alive.wait_for(1)
            code, reply, err = cell.cli("reset")
            assert code == 0 and reply["ok"] is True, (reply, err)
            for point, (p, q) in enumerate(zip(TEACH_POINTS, TEACH_ROTATIONS, strict=True), 1):
                cell.move(p, q)
                code, reply, err = cell.cli("teach")
                assert code == 0 and reply["point"] == point, (reply, err)
            assert reply["home_done"] is True

            # The homed pose through the router: same bound as the peer test (see there).
            position, q = (0.3, 0.2, 0.1), (0.8775825618903728, 0.0, 0.479425538604203, 0.0)
            docs = cell.homed_after(K, cell.move(position, q))
            sigma_theta = taught_frame_sigma_rad(NOISE_MM, N)
            sp, sr = NOISE_MM * 1e-3, math.radians(NOISE_DEG)
            r = math.dist(position, (0.0, 0.0, 0.0))
            check = pose_check(docs, position, scipy_rotation(q))
            assert_pose(
                check,
                math.sqrt(sp**2 / K + sp**2 / N + (r * sigma_theta) ** 2),
                math.sqrt(sr**2 / K + sigma_theta**2),
                noise_mm=NOISE_MM,
                noise_deg=NOISE_DEG,
            )

            mark = alive.mark()
            router.restart()
            alive.wait_for_match(lambda s: s.kind == "DELETE", start=mark, what="token lost")
            alive.wait_for_match(
                lambda s: s.kind == "PUT", start=mark, timeout_s=20, what="token back"
            )
            # Poses flow again (raw in and homed out through the new router) ...
            back = cell.homed_after(1, cell.sim.samples_sent, timeout_s=20)[0]
            assert back["frame"] == "homed" and back["home_done"] is True
            # ... and commands are answered, the homing intact.
            assert cell.status()["home_done"] is True
            code, reply, err = cell.cli("zero")
            assert code == 0 and reply["zero_done"] is True, (reply, err)
            docs = cell.homed_after(K, cell.sim.samples_sent)
            check = pose_check(docs, (0.0, 0.0, 0.0), Rotation.identity())
            both = math.sqrt(1 / K + 1 / N)
            assert_pose(check, sp * both, sr * both, noise_mm=NOISE_MM, noise_deg=NOISE_DEG)
            alive.close()
        assert service.proc is not None and service.proc.returncode == 0
