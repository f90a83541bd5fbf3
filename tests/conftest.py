import os

import pytest

# 2-core CI machines: keep torch from oversubscribing when tests run
os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture(scope="session", autouse=True)
def _cell_locks_in_tmp(tmp_path_factory):
    """The cells' device locks (fitngp.cell.runs.CellLock) of this test session live in a folder of
    its own: a session in another checkout drives its own simulated cells."""
    before = os.environ.get("FITNGP_LOCK_DIR")
    os.environ["FITNGP_LOCK_DIR"] = str(tmp_path_factory.mktemp("locks"))
    yield
    if before is None:
        os.environ.pop("FITNGP_LOCK_DIR", None)
    else:
        os.environ["FITNGP_LOCK_DIR"] = before


@pytest.fixture(scope="session", autouse=True)
def _session_cwd_in_tmp(tmp_path_factory):
    """Module- and session-scoped fixtures run in a folder of their own, too (see below)."""
    before = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("cwd"))
    yield
    os.chdir(before)


@pytest.fixture(scope="module", autouse=True)
def _module_cwd_in_tmp(tmp_path_factory):
    """Each module's module-scoped fixtures run in a folder of their own: a fixture that saves a
    calibration (which records the cell's current one under ./runs/calibration) must not change
    the hand-eye another module's scan fixture believes (test_scan_execute's resumed scan came
    out 7 mrad off its module fixture's uninterrupted one after test_calib_flow ran)."""
    before = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("module"))
    yield
    os.chdir(before)


@pytest.fixture(autouse=True)
def _cwd_in_tmp(tmp_path, monkeypatch):
    """Every test runs in its own folder: what the cell writes under the current folder (runs/,
    the record of the current calibration) never lands in the checkout or leaks between tests."""
    monkeypatch.chdir(tmp_path)
