"""Fixtures of the interop tests (``make test-interop``): a real zenohd 1.10.2 with its REST
plugin, and the service with the simulator behind it.

``make test-interop`` builds what they need first (``tests/interop/build_rust.sh``,
``tests/interop/zenohd.sh``) and passes the zenohd folder as ``ZENOHD_DIR``.
"""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from support.interop import RoutedCell, find_cargo
from support.zenohd import ZENOHD_SCRIPT, ZENOHD_VERSION, Zenohd, find_zenohd_dir

BUILD_RUST = Path(__file__).resolve().parent / "build_rust.sh"


@pytest.fixture(scope="session")
def rust_programs() -> dict[str, Path]:
    """The Rust programs of this folder, built by ``build_rust.sh`` (once, into the cache):
    name (``ros2_peer``, ``hiroz_peer``, ``mcap_reader``, ...) to binary."""
    done = subprocess.run(
        ["bash", str(BUILD_RUST)], capture_output=True, text=True, timeout=3600, check=False
    )
    if done.returncode != 0:
        pytest.fail(f"build_rust.sh failed:\n{done.stderr[-3000:]}")
    pairs = (line.split("=", 1) for line in done.stdout.strip().splitlines())
    return {name: Path(path) for name, path in pairs}


@pytest.fixture(scope="session")
def ros2_peer(rust_programs: dict[str, Path]) -> Path:
    """``ros2-peer`` (natnet_zenoh's ROS 2 layer)."""
    return rust_programs["ros2_peer"]


@pytest.fixture(scope="session")
def hiroz_peer(rust_programs: dict[str, Path]) -> Path:
    """``hiroz-peer`` (ZettaScale's hiroz 0.2.1)."""
    return rust_programs["hiroz_peer"]


@pytest.fixture(scope="session")
def mcap_reader(rust_programs: dict[str, Path]) -> Path:
    """``mcap-reader`` (the MCAP project's Rust crate ``mcap`` 0.26)."""
    return rust_programs["mcap_reader"]


@pytest.fixture(scope="session")
def zenohd_dir() -> Path:
    """The folder of ``zenohd`` and ``libzenoh_plugin_rest.so`` (skips only when they are
    missing and cargo, which builds them, is missing too)."""
    found = find_zenohd_dir()
    if found is not None:
        return found
    if find_cargo() is None:
        pytest.skip(f"no zenohd {ZENOHD_VERSION} (ZENOHD_DIR) and no cargo to build one")
    script = ZENOHD_SCRIPT.relative_to(ZENOHD_SCRIPT.parents[2])
    pytest.fail(
        f"no zenohd {ZENOHD_VERSION} with its REST plugin: run {script} (make test-interop"
        " does) or set ZENOHD_DIR to a folder that holds both"
    )


@pytest.fixture(scope="module")
def zenohd(zenohd_dir: Path) -> Iterator[Zenohd]:
    """A zenohd (``deploy/zenoh/router.json5``, listeners on free loopback ports) for the
    tests of one module."""
    with Zenohd(zenohd_dir) as router:
        yield router


@pytest.fixture(scope="module")
def routed_cell(zenohd: Zenohd, tmp_path_factory: pytest.TempPathFactory) -> Iterator[RoutedCell]:
    """The service (client mode) and the simulator on ``zenohd``, for one module's tests."""
    with RoutedCell(zenohd, tmp_path_factory.mktemp("calibration")) as cell:
        yield cell


@pytest.fixture
def router(zenohd_dir: Path) -> Iterator[str]:
    """A zenohd with its default configuration on a free loopback port (no scouting), as
    ``rmw_zenohd`` is on a ROS machine."""
    with Zenohd(zenohd_dir, config=None) as zenohd:
        yield zenohd.endpoint
