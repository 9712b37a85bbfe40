"""The simulated tracker and the Zenoh test infrastructure, over real Zenoh on loopback.

Expected poses are derived independently of the simulator's maths: the samples are
mapped back into F_c with the simulator's ground truth using numpy/scipy, and the
residual must be within 5 sigma of the configured noise.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import zenoh
from scipy.spatial.transform import Rotation

from support.sessions import (
    Collector,
    Received,
    RouterProcess,
    SessionFactory,
    free_port,
    get_json,
    get_json_when_ready,
    is_matching,
    open_session,
    tcp_endpoint,
    wait_until,
    zenoh_config,
)
from tracker_homing.cli.sim import add_sim_arguments, run_sim
from tracker_homing.core.rotations import Quat
from tracker_homing.sim.simulator import (
    BaseOffset,
    SimSample,
    SimTruth,
    SimulatedCell,
    SimulatedTracker,
    parse_base_json,
    parse_pose_json,
)

Array = npt.NDArray[np.float64]

NOISE_MM = 0.3
NOISE_DEG = 0.05
SIGMA_P = NOISE_MM * 1e-3  # m
SIGMA_R = np.radians(NOISE_DEG)  # rad
R_CMD = Rotation.from_euler("ZYX", [30.0, -20.0, 10.0], degrees=True)
_Q = R_CMD.as_quat(scalar_first=True)
Q_CMD: Quat = (float(_Q[0]), float(_Q[1]), float(_Q[2]), float(_Q[3]))  # (w, x, y, z)
P_CMD = (0.25, -0.10, 0.05)


# ---------------------------------------------------------------------- helpers
def pose_of(doc: dict[str, Any]) -> tuple[Array, Array]:
    """(p_b [m], R_b,tr) of a raw-sample JSON document (orientation or rotmat)."""
    p = doc["position"]
    p_b = np.array([p["x"], p["y"], p["z"]], dtype=np.float64)
    if "rotmat" in doc:
        r_b = np.array(doc["rotmat"], dtype=np.float64)
    else:
        o = doc["orientation"]
        r_b = Rotation.from_quat([o["x"], o["y"], o["z"], o["w"]]).as_matrix()
    return p_b, r_b


def to_cell(truth: SimTruth, p_b: Array, r_b: Array) -> tuple[Array, Array]:
    """Map a pose from F_b to F_c with the ground truth: p_c = R_bcᵀ(p_b − p_bc)."""
    r_bc = np.array(truth.r_bc, dtype=np.float64)
    p_bc = np.array(truth.p_bc, dtype=np.float64)
    return r_bc.T @ (p_b - p_bc), r_bc.T @ r_b


def assert_within_noise(
    truth: SimTruth,
    docs: Sequence[dict[str, Any]],
    position_c: Sequence[float],
    rotation_c: Rotation,
    k: float = 5.0,
) -> None:
    """Every sample's pose, in F_c, is within k sigma (per axis) of the commanded pose."""
    assert docs, "no samples to check"
    r_cmd = rotation_c.as_matrix()
    pos_err = []
    rot_err = []
    for doc in docs:
        p_c, r_c = to_cell(truth, *pose_of(doc))
        pos_err.append(p_c - np.asarray(position_c))
        rot_err.append(Rotation.from_matrix(r_cmd.T @ r_c).as_rotvec())
    pos = np.abs(np.array(pos_err))
    rot = np.abs(np.array(rot_err))
    assert pos.max() < k * SIGMA_P, f"position error {pos.max() * 1e3:.3f} mm"
    assert rot.max() < k * SIGMA_R, f"rotation error {np.degrees(rot.max()):.4f} deg"


def docs_of(items: Sequence[Received]) -> list[dict[str, Any]]:
    return [item.json() for item in items]


@pytest.fixture
def router_endpoint(router: RouterProcess) -> str:
    return router.endpoint


# ---------------------------------------------------------------------- infrastructure
def test_zenoh_config_sets_endpoints_and_turns_multicast_off() -> None:
    port = free_port()
    cfg = zenoh_config("client", connect=[tcp_endpoint(port)])
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("connect/endpoints")) == [f"tcp/127.0.0.1:{port}"]
    assert json.loads(cfg.get_json("listen/endpoints")) == []
    assert json.loads(cfg.get_json("connect/timeout_ms")) == 5000
    peer = zenoh_config("peer", listen=["tcp/127.0.0.1:1"], gossip=False)
    assert json.loads(peer.get_json("scouting/gossip/enabled")) is False
    assert json.loads(peer.get_json("listen/endpoints")) == ["tcp/127.0.0.1:1"]


def test_wait_until_returns_value_or_fails_clearly() -> None:
    assert wait_until(lambda: 42, timeout_s=1.0) == 42
    with pytest.raises(AssertionError, match="waiting for the impossible"):
        wait_until(lambda: False, timeout_s=0.05, what="the impossible")


def test_client_without_router_fails_to_open() -> None:
    cfg = zenoh_config("client", connect=[tcp_endpoint(free_port())], connect_timeout_ms=0)
    with pytest.raises(zenoh.ZError):
        zenoh.open(cfg)


def test_router_process_reports_a_busy_port() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        proc = RouterProcess(busy.getsockname()[1])
        with pytest.raises(RuntimeError, match="Address already in use"):
            proc.start()
        assert not proc.is_running()


def test_router_routes_between_clients_and_survives_restart(
    router: RouterProcess, zsession: SessionFactory
) -> None:
    a = zsession("client", connect=[router.endpoint])
    b = zsession("peer", connect=[router.endpoint])
    assert a.info.routers_zid() and b.info.routers_zid()
    with Collector(a, "test/route/**") as col:
        wait_until(lambda: _put_and_seen(b, col, "test/route/1"), 10.0, 0.05, what="first put")
        old_pid = router.pid
        router.restart()
        assert router.pid != old_pid and router.is_running()
        wait_until(lambda: a.info.routers_zid(), 15.0, what="client reconnect")
        wait_until(lambda: b.info.routers_zid(), 15.0, what="peer reconnect")
        col.clear()
        wait_until(lambda: _put_and_seen(b, col, "test/route/2"), 15.0, 0.05, what="put after")
    assert router.stop() == 0
    assert any(line.startswith("ROUTER STOPPED") for line in router.output)


def _put_and_seen(session: zenoh.Session, col: Collector, key: str) -> bool:
    session.put(key, b"ping")
    return any(item.key == key for item in col.items())


def test_peer_listening_and_client_connecting_directly_exchange_data(
    zsession: SessionFactory,
) -> None:
    """No router: a peer listens, a client (and a peer) connect straight to it."""
    endpoint = tcp_endpoint(free_port())
    listener = zsession("peer", listen=[endpoint])
    client = zsession("client", connect=[endpoint])
    other_peer = zsession("peer", connect=[endpoint])
    assert client.info.peers_zid() == [listener.zid()]
    assert other_peer.info.peers_zid() == [listener.zid()]

    def on_query(query: zenoh.Query) -> None:
        query.reply(query.key_expr, b'{"ok": true}', encoding=zenoh.Encoding.APPLICATION_JSON)

    queryable = listener.declare_queryable("direct/q", on_query)
    with (
        Collector(listener, "direct/up") as up,
        Collector(client, "direct/down") as down,
    ):
        wait_until(lambda: _put_and_seen(client, up, "direct/up"), 10.0, 0.05, what="client->peer")
        wait_until(lambda: _put_and_seen(other_peer, up, "direct/up"), 10.0, 0.05, what="p->p")
        wait_until(lambda: _put_and_seen(listener, down, "direct/down"), 10.0, 0.05, what="down")
        assert get_json_when_ready(client, "direct/q") == [(True, {"ok": True})]
    queryable.undeclare()


def test_queryable_replies_ok_err_and_deferred(
    router: RouterProcess, zsession: SessionFactory
) -> None:
    server = zsession("client", connect=[router.endpoint])
    client = zsession("client", connect=[router.endpoint])
    held: list[zenoh.Query] = []
    held_cv = threading.Condition()

    def on_query(query: zenoh.Query) -> None:
        name = str(query.key_expr).rsplit("/", 1)[-1]
        if name == "ok":
            body = {"echo": json.loads(query.payload.to_bytes()) if query.payload else None}
            body["n"] = query.parameters.get("n")
            query.reply(query.key_expr, json.dumps(body), encoding=zenoh.Encoding.APPLICATION_JSON)
        elif name == "err":
            err = {"ok": False, "error": "bad_request", "message": "no"}
            query.reply_err(json.dumps(err), encoding=zenoh.Encoding.APPLICATION_JSON)
        elif name == "text":
            query.reply(query.key_expr, "plain words")
        else:  # held, answered later from the test thread
            with held_cv:
                held.append(query)
                held_cv.notify_all()

    queryable = server.declare_queryable("svc/**", on_query)
    assert get_json_when_ready(client, "svc/ok?n=3", {"a": 1}) == [
        (True, {"echo": {"a": 1}, "n": "3"})
    ]
    assert get_json(client, "svc/err") == [
        (False, {"ok": False, "error": "bad_request", "message": "no"})
    ]
    assert get_json(client, "svc/text") == [(True, "plain words")]

    replies = client.get("svc/later", timeout=10.0)  # returns at once; replies come later
    with held_cv:
        assert held_cv.wait_for(lambda: bool(held), timeout=10.0)
    query = held.pop()
    query.reply(query.key_expr, b'{"late": true}', encoding=zenoh.Encoding.APPLICATION_JSON)
    # Dropping finalises the query: the get ends now, not at its timeout.
    query.drop()
    got = [r.ok for r in replies]
    assert len(got) == 1 and got[0] is not None
    assert json.loads(got[0].payload.to_bytes()) == {"late": True}
    assert str(got[0].encoding) == "application/json"
    queryable.undeclare()


def test_ring_channel_keeps_the_latest_and_liveliness_tokens(
    router: RouterProcess, zsession: SessionFactory
) -> None:
    pub_session = zsession("client", connect=[router.endpoint])
    sub_session = zsession("client", connect=[router.endpoint])
    ring = sub_session.declare_subscriber("ring/x", zenoh.handlers.RingChannel(8))
    with Collector(sub_session, "ring/x") as col:
        publisher = pub_session.declare_publisher(
            "ring/x", congestion_control=zenoh.CongestionControl.BLOCK
        )
        assert publisher.congestion_control == zenoh.CongestionControl.BLOCK
        wait_until(lambda: is_matching(publisher), 10.0, what="matching subscriber")
        for i in range(100):
            publisher.put(str(i))
        col.wait_for(100)  # the undrained ring did not stall the session
        kept = []
        while (sample := ring.try_recv()) is not None:
            kept.append(int(sample.payload.to_string()))
        assert 1 <= len(kept) <= 8 and kept[-1] == 99
    with Collector(sub_session, "alive/**", liveliness=True) as alive:
        token = pub_session.liveliness().declare_token("alive/t1")
        alive.wait_for_match(lambda r: r.key == "alive/t1" and r.kind == "PUT")

        def tokens() -> list[str]:
            replies = sub_session.liveliness().get("alive/**", timeout=5.0)
            return [str(r.ok.key_expr) for r in replies if r.ok is not None]

        assert wait_until(tokens, 10.0, 0.05, what="liveliness get") == ["alive/t1"]
        token.undeclare()
        alive.wait_for_match(lambda r: r.key == "alive/t1" and r.kind == "DELETE")


def test_collector_wait_for_match_honours_start_and_times_out(
    router: RouterProcess, zsession: SessionFactory
) -> None:
    s = zsession("client", connect=[router.endpoint])
    with Collector(s, "c/**", capacity=4) as col:
        wait_until(lambda: _put_and_seen(s, col, "c/warm"), 10.0, 0.05, what="warm-up")
        s.put("c/fence", b"")  # in order after every warm-up put
        col.wait_for_match(lambda r: r.key == "c/fence")
        mark = col.mark()
        for i in range(10):
            s.put("c/n", str(i))
        col.wait_for(mark + 10)
        assert len(col.items()) == 4 and col.count == mark + 10  # ring of 4
        assert col.wait_for_match(lambda r: r.text() == "9", start=mark).text() == "9"
        with pytest.raises(AssertionError, match="never"):
            col.wait_for_match(lambda r: r.text() == "nope", timeout_s=0.1, what="never")


# ---------------------------------------------------------------------- simulator
@pytest.fixture
def routed(router: RouterProcess, zsession: SessionFactory) -> tuple[zenoh.Session, zenoh.Session]:
    """(the simulator's peer session, the test's client session), both via the router."""
    return (
        zsession("peer", connect=[router.endpoint]),
        zsession("client", connect=[router.endpoint]),
    )


def test_sim_publishes_noisy_samples_of_the_commanded_pose(
    routed: tuple[zenoh.Session, zenoh.Session],
) -> None:
    sim_session, client = routed
    with (
        Collector(client, "tracker/vive1/raw") as col,
        SimulatedTracker(
            sim_session, "vive1", noise_mm=NOISE_MM, noise_deg=NOISE_DEG, seed=3
        ) as sim,
    ):
        sim.move_to(P_CMD, Q_CMD)
        start = sim.samples_sent  # samples from here on are at the commanded pose
        col.wait_for_match(lambda r: r.json()["seq"] >= start + 500, timeout_s=30.0)
        sent = sim.samples_sent
        items = col.items()
    docs = [d for d in docs_of(items) if d["seq"] >= start]
    assert len(docs) >= 500

    # Exactly the contract §5 shape and encoding.
    for item, doc in zip(items[-5:], docs[-5:], strict=True):
        assert item.encoding == "application/json"
        assert set(doc) == {"position", "orientation", "stamp", "seq"}
        assert set(doc["position"]) == {"x", "y", "z"}
        assert set(doc["orientation"]) == {"x", "y", "z", "w"}

    # Nothing lost (reliable + BLOCK): consecutive seqs, as many as were sent.
    seqs = [d["seq"] for d in docs_of(items)]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert seqs[-1] < sent
    stamps = [d["stamp"] for d in docs]
    assert stamps == sorted(stamps)
    period_ms = (stamps[-1] - stamps[0]) / (len(stamps) - 1) * 1e3
    print(f"sim: {len(docs)} samples, mean period {period_ms:.3f} ms (nominal 4 ms)")

    assert_within_noise(sim.truth, docs, P_CMD, R_CMD)
    # The noise is really there, at the configured size (per-axis sample std).
    p_c = np.array([to_cell(sim.truth, *pose_of(d))[0] for d in docs])
    std_mm = p_c.std(axis=0) * 1e3
    assert np.all((std_mm > 0.8 * NOISE_MM) & (std_mm < 1.2 * NOISE_MM)), std_mm

    # Unit quaternions with both signs relative to the true one.
    _, q_true = sim.truth.to_base(P_CMD, Q_CMD)
    ref = np.array([q_true[1], q_true[2], q_true[3], q_true[0]])
    quats = np.array([[d["orientation"][k] for k in "xyzw"] for d in docs])
    assert np.allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-12)
    negative = float(np.mean(quats @ ref < 0.0))
    assert 0.3 < negative < 0.7, negative


def test_sim_rotmat_mode_and_explicit_truth(routed: tuple[zenoh.Session, zenoh.Session]) -> None:
    sim_session, client = routed
    r_bc = Rotation.from_euler("XYZ", [90.0, 0.0, 45.0], degrees=True).as_matrix()
    truth = SimTruth(
        r_bc=tuple(tuple(float(v) for v in row) for row in r_bc),  # type: ignore[arg-type]
        p_bc=(1.0, 2.0, 3.0),
    )
    with (
        Collector(client, "cell/t2/raw") as col,
        SimulatedTracker(sim_session, "t2", prefix="cell", truth=truth, rotmat=True) as sim,
    ):
        sim.move_to(P_CMD, R_CMD.as_matrix())
        start = sim.samples_sent
        col.wait_for_match(lambda r: r.json()["seq"] >= start + 50, timeout_s=30.0)
    docs = [d for d in docs_of(col.items()) if d["seq"] >= start]
    assert set(docs[0]) == {"position", "rotmat", "stamp", "seq"}
    for doc in docs:
        m = np.array(doc["rotmat"])
        assert np.allclose(m.T @ m, np.eye(3), atol=1e-12) and np.linalg.det(m) > 0
    assert_within_noise(truth, docs, P_CMD, R_CMD)
    # The expected F_b position, computed directly from the known transform.
    p_b = np.array([pose_of(d)[0] for d in docs]).mean(axis=0)
    assert np.allclose(p_b, np.array([1.0, 2.0, 3.0]) + r_bc @ np.array(P_CMD), atol=5 * SIGMA_P)


def test_pause_resume_send_samples_and_jump(routed: tuple[zenoh.Session, zenoh.Session]) -> None:
    sim_session, client = routed
    with (
        Collector(client, "tracker/vive2/raw") as col,
        SimulatedTracker(sim_session, "vive2", seed=5) as sim,
    ):
        sim.move_to(P_CMD, Q_CMD)
        col.wait_for(10, timeout_s=30.0)
        sim.pause()
        assert sim.paused
        s0 = sim.samples_sent
        sim.jump(after_samples=25)  # default: +10 mm along X_c
        burst = sim.send_samples(50)
        assert [s.seq for s in burst] == list(range(s0, s0 + 50))
        last = col.wait_for_match(lambda r: r.json()["seq"] == s0 + 49, timeout_s=30.0)
        assert last.json()["seq"] == s0 + 49
        assert sim.samples_sent == s0 + 50  # nothing periodic while paused
        docs = [d for d in docs_of(col.items()) if d["seq"] >= s0]
        assert [d["seq"] for d in docs] == list(range(s0, s0 + 50))
        jumped = (P_CMD[0] + 0.01, P_CMD[1], P_CMD[2])
        assert_within_noise(sim.truth, docs[:25], P_CMD, R_CMD)
        assert_within_noise(sim.truth, docs[25:], jumped, R_CMD)
        assert sim.commanded[0] == pytest.approx(jumped)

        sim.resume()
        col.wait_for_match(lambda r: r.json()["seq"] >= s0 + 60, timeout_s=30.0)
        assert not sim.paused
    assert sim.samples_sent >= s0 + 60


def test_sim_stop_joins_its_thread_and_is_idempotent(zsession: SessionFactory) -> None:
    session = zsession("peer")
    sim = SimulatedTracker(session, "stopper", rate_hz=1000.0).start()
    assert sim.running
    wait_until(lambda: sim.samples_sent > 5, 10.0, what="samples")
    sim.pause()
    sim.stop()
    sim.stop()
    assert not sim.running
    assert not [t for t in threading.enumerate() if t.name == "sim-stopper"]
    with pytest.raises(ValueError):
        SimulatedTracker(session, "bad", rate_hz=0.0)


def test_extra_sink_gets_the_same_samples_without_zenoh() -> None:
    class ListSink:
        def __init__(self) -> None:
            self.samples: list[SimSample] = []
            self.closed = False

        def emit(self, sample: SimSample) -> None:
            self.samples.append(sample)

        def close(self) -> None:
            self.closed = True

    sink = ListSink()
    sim = SimulatedTracker(None, "nozenoh", extra_sinks=[sink], seed=1).start()
    sim.pause()
    n = sim.samples_sent
    sim.send_samples(20)
    sim.stop()
    assert [s.seq for s in sink.samples[-20:]] == list(range(n, n + 20)) and sink.closed


def test_same_seed_same_hidden_frame() -> None:
    a = SimulatedTracker(None, "a", seed=11).truth
    b = SimulatedTracker(None, "b", seed=11).truth
    c = SimulatedTracker(None, "c", seed=12).truth
    assert a == b and a != c
    m = np.array(a.r_bc)
    assert np.allclose(m.T @ m, np.eye(3), atol=1e-12) and np.linalg.det(m) > 0


def test_parse_pose_json_accepts_quaternion_rotmat_or_nothing() -> None:
    p, q = parse_pose_json(b'{"position": {"x": 1, "y": 2, "z": 3}}')
    assert p == (1.0, 2.0, 3.0) and q == (1.0, 0.0, 0.0, 0.0)
    body = {"position": {"x": 0, "y": 0, "z": 0}, "rotmat": R_CMD.as_matrix().tolist()}
    _, q2 = parse_pose_json(json.dumps(body).encode())
    assert np.allclose(np.abs(np.dot(q2, Q_CMD)), 1.0)
    for bad in (
        b"nope",
        b"[]",
        b'{"position": {"x": 1}}',
        b'{"position": {"x": NaN, "y": 0, "z": 0}}',
    ):
        with pytest.raises(ValueError):
            parse_pose_json(bad)


# ---------------------------------------------------------------------- CLI
@pytest.fixture
def sim_process() -> Iterator[list[subprocess.Popen[str]]]:
    """Started ``python -m tracker_homing.cli sim`` processes, killed if a test leaves them."""
    procs: list[subprocess.Popen[str]] = []
    yield procs
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def _start_sim(procs: list[subprocess.Popen[str]], *args: str) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "tracker_homing.cli", "sim", *args]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True
    )
    procs.append(proc)
    return proc


def _sigterm(proc: subprocess.Popen[str]) -> tuple[int, str]:
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=15)
    return proc.returncode, err


def test_sim_cli_answers_goto_and_truth_via_router(
    router: RouterProcess, zsession: SessionFactory, sim_process: list[subprocess.Popen[str]]
) -> None:
    proc = _start_sim(
        sim_process,
        *("--tracker", "cli1", "--mode", "client", "--connect", router.endpoint),
        *("--rate", "200", "--seed", "9"),
    )
    client = zsession("client", connect=[router.endpoint])
    [(ok, truth_doc)] = get_json_when_ready(client, "tracker/cli1/sim/truth", timeout_s=30.0)
    assert ok and set(truth_doc) >= {"r_bc", "p_bc"}
    truth = SimTruth(
        r_bc=tuple(tuple(row) for row in truth_doc["r_bc"]),  # type: ignore[arg-type]
        p_bc=(truth_doc["p_bc"]["x"], truth_doc["p_bc"]["y"], truth_doc["p_bc"]["z"]),
    )
    assert truth == SimulatedTracker(None, "x", seed=9).truth  # the seed fixes the frame

    w, x, y, z = Q_CMD
    goto = {
        "position": dict(zip("xyz", P_CMD, strict=True)),
        "orientation": dict(x=x, y=y, z=z, w=w),
    }
    with Collector(client, "tracker/cli1/raw") as col:
        [(ok, reply)] = get_json(client, "tracker/cli1/sim/goto", goto)
        assert ok and reply["ok"] is True
        after = reply["seq"]  # samples from this seq on are at the new pose
        col.wait_for_match(lambda r: r.json()["seq"] >= after + 40, timeout_s=30.0)
    docs = [d for d in docs_of(col.items()) if d["seq"] >= after]
    assert_within_noise(truth, docs, P_CMD, R_CMD)

    [(ok, err)] = get_json(client, "tracker/cli1/sim/goto", b"{not json")
    assert not ok and err["error"] == "bad_request"
    [(ok, err)] = get_json(client, "tracker/cli1/sim/goto")
    assert not ok and err["error"] == "bad_request"

    code, stderr = _sigterm(proc)
    assert code == 0, stderr
    assert "tracker/cli1/raw" in stderr and "stopped after" in stderr


def test_sim_cli_peer_listening_serves_a_direct_client(
    zsession: SessionFactory, sim_process: list[subprocess.Popen[str]]
) -> None:
    """Peer mode, no router: the sim listens and the test's client connects to it."""
    endpoint = tcp_endpoint(free_port())
    proc = _start_sim(sim_process, "--tracker", "p1", "--listen", endpoint, "--rotmat")
    client = zsession("client", connect=[endpoint], connect_timeout_ms=30000)
    with Collector(client, "tracker/p1/raw") as col:
        [(ok, _)] = get_json_when_ready(client, "tracker/p1/sim/truth", timeout_s=30.0)
        assert ok
        doc = col.wait_for(5, timeout_s=30.0)[-1].json()
    assert "rotmat" in doc and "orientation" not in doc
    code, stderr = _sigterm(proc)
    assert code == 0, stderr


def test_run_sim_in_process_stops_on_event(router: RouterProcess, zsession: SessionFactory) -> None:
    parser = add_sim_arguments(argparse.ArgumentParser())
    ns = parser.parse_args(["--tracker", "inproc", "--connect", router.endpoint, "--rate", "100"])
    stop = threading.Event()
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(run_sim(ns, stop)))
    thread.start()
    try:
        client = zsession("client", connect=[router.endpoint])
        goto = {"position": {"x": 0.1, "y": 0.0, "z": 0.0}}
        [(ok, reply)] = get_json_when_ready(client, "tracker/inproc/sim/goto", goto, 30.0)
        assert ok and reply["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    finally:
        stop.set()
        thread.join(15)
    assert result == [0]


def test_open_session_closes(router: RouterProcess) -> None:
    with open_session("client", connect=[router.endpoint]) as s:
        assert not s.is_closed()
    assert s.is_closed()


# ---------------------------------------------------------------------- a shared base frame
def _euler_rotation(rpy_deg: Sequence[float]) -> Rotation:
    """R_d = Rz(yaw) Ry(pitch) Rx(roll) from (roll, pitch, yaw) [deg], by scipy."""
    roll, pitch, yaw = rpy_deg
    return Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True)


def _expected_raw(
    truth: SimTruth, offset: BaseOffset, p_c: Sequence[float], r_c: Rotation
) -> tuple[Array, Rotation]:
    """p_b, R_b,tr of a pose in F_c after F_b moved by ``offset``, computed with scipy."""
    r_bc = Rotation.from_matrix(np.array(truth.r_bc))
    p_b0 = np.array(truth.p_bc) + r_bc.apply(p_c)
    r_d = _euler_rotation(offset.rotate_deg)
    return r_d.apply(p_b0) + np.array(offset.translate_mm) * 1e-3, r_d * r_bc * r_c


def _assert_sample(
    sample: SimSample, truth: SimTruth, offset: BaseOffset, p_c: Sequence[float], r_c: Rotation
) -> None:
    p_b, r_b = _expected_raw(truth, offset, p_c, r_c)
    assert np.allclose(sample.position, p_b, atol=1e-12), (sample.position, p_b)
    w, x, y, z = sample.orientation
    got = Rotation.from_quat([x, y, z, w])
    assert (got.inv() * r_b).magnitude() < 1e-9


def test_cell_trackers_share_one_base_and_move_with_it() -> None:
    cell = SimulatedCell(None, ["vive1", "ref1"], noise_mm=0.0, noise_deg=0.0, seed=9)
    assert cell.base.initial == SimulatedTracker(None, "x", seed=9).truth  # same seed, same F_b
    vive, ref = cell.trackers["vive1"], cell.trackers["ref1"]
    assert vive.truth == ref.truth == cell.base.initial
    poses = {"vive1": (P_CMD, R_CMD), "ref1": ((0.8, 0.1, 0.0), Rotation.identity())}
    for tracker_id, (p_c, r_c) in poses.items():
        cell.trackers[tracker_id].move_to(p_c, r_c.as_matrix())
    initial = cell.base.initial
    for _ in range(3):
        for tracker_id, (p_c, r_c) in poses.items():
            _assert_sample(cell.trackers[tracker_id].sample(), initial, BaseOffset(), p_c, r_c)

    bump = BaseOffset(translate_mm=(20.0, 0.0, 0.0), rotate_deg=(0.0, 0.0, 2.0))
    first = {t: s.samples_sent for t, s in cell.trackers.items()}
    assert cell.move_base(bump) == first  # the next sample of each reflects it
    assert cell.base.offset == bump and vive.truth == ref.truth == cell.base.truth
    for _ in range(3):
        for tracker_id, (p_c, r_c) in poses.items():
            _assert_sample(cell.trackers[tracker_id].sample(), initial, bump, p_c, r_c)
    # The reference's raw pose moved by exactly the rigid change T: p' = R_d p + t.
    p_ref0, _ = _expected_raw(initial, BaseOffset(), *poses["ref1"])
    moved = np.array(ref.sample().position)
    shift = np.array([0.02, 0.0, 0.0])
    assert np.allclose(moved, _euler_rotation((0, 0, 2)).apply(p_ref0) + shift, atol=1e-12)

    # Not cumulative: a second move is measured from where F_b began, zero puts it back.
    tilt = BaseOffset(translate_mm=(0.0, -5.0, 3.0), rotate_deg=(1.0, -2.0, 0.5))
    cell.move_base(tilt)
    _assert_sample(vive.sample(), initial, tilt, *poses["vive1"])
    cell.move_base(BaseOffset())
    _assert_sample(vive.sample(), initial, BaseOffset(), *poses["vive1"])
    assert vive.truth == initial


def test_moving_the_base_is_atomic_per_sample_while_publishing() -> None:
    """Samples stream while another thread moves F_b back and forth: every sample reflects
    exactly the move in force from the seq that move reported."""

    class ListSink:
        def __init__(self) -> None:
            self.samples: list[SimSample] = []

        def emit(self, sample: SimSample) -> None:
            self.samples.append(sample)

        def close(self) -> None:
            pass

    sinks = {"a": ListSink(), "b": ListSink()}
    cell = SimulatedCell(
        None,
        ["a", "b"],
        rate_hz=2000.0,
        noise_mm=0.0,
        noise_deg=0.0,
        seed=2,
        extra_sinks={t: [sink] for t, sink in sinks.items()},
    )
    cell.trackers["b"].move_to((0.3, -0.2, 0.1))
    offsets = [BaseOffset((10.0 * i, -3.0, 1.0), (0.5 * i, 1.0, -0.25 * i)) for i in range(1, 21)]
    moves: list[tuple[dict[str, int], BaseOffset]] = []
    with cell:
        for offset in offsets:
            moves.append((cell.move_base(offset), offset))
            target = {t: s + 5 for t, s in moves[-1][0].items()}
            wait_until(
                lambda target=target: all(  # type: ignore[misc]
                    cell.trackers[t].samples_sent > n for t, n in target.items()
                ),
                10.0,
                0.001,
                what="samples after a move",
            )
    initial = cell.base.initial
    poses = {
        "a": ((0.0, 0.0, 0.0), Rotation.identity()),
        "b": ((0.3, -0.2, 0.1), Rotation.identity()),
    }
    checked = 0
    for tracker_id, sink in sinks.items():
        starts = [seqs[tracker_id] for seqs, _ in moves]
        assert starts == sorted(starts)
        for sample in sink.samples:
            in_force = [
                offset
                for start, (_, offset) in zip(starts, moves, strict=True)
                if sample.seq >= start
            ]
            if in_force:
                _assert_sample(sample, initial, in_force[-1], *poses[tracker_id])
                checked += 1
    assert checked >= 2 * 20 * 5


def test_parse_base_json_accepts_offsets_and_refuses_nonsense() -> None:
    offset = parse_base_json(
        b'{"translate_mm": {"x": 20, "y": 0, "z": -1.5}, "rotate_deg": {"roll": 0, "pitch": 0,'
        b' "yaw": 2}}'
    )
    assert offset == BaseOffset((20.0, 0.0, -1.5), (0.0, 0.0, 2.0))
    assert parse_base_json(b"{}") == BaseOffset()
    assert np.allclose(offset.r_delta, _euler_rotation((0, 0, 2)).as_matrix(), atol=1e-15)
    for bad in (
        b"nope",
        b"[]",
        b'{"translate": {"x": 1}}',
        b'{"translate_mm": {"x": 1}}',
        b'{"translate_mm": {"x": 1e9, "y": 0, "z": 0}}',
        b'{"rotate_deg": {"roll": NaN, "pitch": 0, "yaw": 0}}',
    ):
        with pytest.raises(ValueError):
            parse_base_json(bad)


def test_parse_pose_json_accepts_roll_pitch_yaw() -> None:
    _, q = parse_pose_json(
        b'{"position": {"x": 0, "y": 0, "z": 0}, "rpy_deg": {"roll": 10, "pitch": 20, "yaw": 30}}'
    )
    w, x, y, z = q
    assert (
        Rotation.from_quat([x, y, z, w]).inv() * _euler_rotation((10, 20, 30))
    ).magnitude() < 1e-9
