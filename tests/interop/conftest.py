"""Fixtures of the interop tests (``make test-interop``): a real zenohd 1.10.2 with its REST
plugin, and the service with the simulator behind it.

``make test-interop`` builds what they need first (``tests/interop/build_rust.sh``,
``tests/interop/zenohd.sh``) and passes the zenohd folder as ``ZENOHD_DIR``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from support.interop import RoutedCell, find_cargo
from support.zenohd import ZENOHD_SCRIPT, ZENOHD_VERSION, Zenohd, find_zenohd_dir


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
