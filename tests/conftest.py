"""Shared fixtures: seeded randomness, a few threads, and rigs loaded once."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("LUMISTAGE_TEST", "1")


def pytest_configure(config: pytest.Config) -> None:
    # One torch thread: on a shared 2-core machine, two threads per test process
    # oversubscribe the cores and made some tests ten times slower.
    import torch

    torch.set_num_threads(1)  # every test process; test files need no fixture of their own


def pytest_sessionstart(session: pytest.Session) -> None:
    # After pytest-xvfb has had its chance to start Xvfb: with no display server at all
    # (a bare machine), Qt runs on its offscreen platform and GL through EGL, instead of
    # aborting the whole run in the first Qt test.
    from app.studio.display import offscreen_when_headless

    offscreen_when_headless()


@pytest.fixture(autouse=True)
def _seeded() -> None:
    import numpy as np
    import torch

    np.random.seed(0)
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def mini_rig():
    from pipeline.physics.rig import load_rig

    return load_rig("mini")


@pytest.fixture(scope="session")
def gt_rig():
    from pipeline.physics.rig import load_rig

    return load_rig("kang2018-gt")


@pytest.fixture(scope="session")
def full_rig():
    from pipeline.physics.rig import load_rig

    return load_rig("kang2018")


@pytest.fixture
def studio_window(qtbot, tmp_path):
    """Open a studio window on the virtual rig (sessions under tmp_path), connected; closed, with
    no worker left, at the end of the test. Call it with a QSize to resize it before showing."""
    windows = []

    def open_window(size=None):
        from app.studio.main_window import MainWindow
        from app.studio.session_state import Step, StepState
        from app.studio.settings import Settings

        settings = Settings()
        settings.set("sessions_root", str(tmp_path / "sessions"))
        w = MainWindow(settings=settings, connect_virtual=True, install_hooks=False)
        qtbot.addWidget(w)
        if size is not None:
            w.resize(size)
        w.show()
        qtbot.waitUntil(lambda: w.state.step_state(Step.RIG) == StepState.DONE, timeout=20_000)
        # the connect marks the rig done before its finish re-enables Connect
        qtbot.waitUntil(w.panels[Step.RIG].connect_button.isEnabled, timeout=10_000)
        windows.append(w)
        return w

    yield open_window
    for w in windows:
        w.close()
        assert not w.pool.active
