"""Suite-wide setup."""

import contextlib
import os
import signal

import pytest


@pytest.fixture(autouse=True, scope="session")
def deliverable_ctrl_c():
    """SIGINT handled as at a terminal for the whole session.

    A suite started as a background job of a non-interactive shell (``nohup``, ``cmd &`` in a
    script) inherits SIGINT ignored, and the commands rightly keep an inherited ignore
    (:mod:`fluxpilot.experiments.signals`), so the Ctrl-C tests would see no Ctrl-C. With
    Python's handler installed here the tests' own SIGINT arrives, and the commands they start
    begin with SIGINT at its default (a handler, unlike an ignore, does not survive exec).
    """
    previous = signal.getsignal(signal.SIGINT)
    if previous is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    if previous is signal.SIG_IGN:
        signal.signal(signal.SIGINT, previous)


@pytest.fixture
def stop_while_locking(monkeypatch):
    """``stop_while_locking(signum)``: from then on ``RunFolder.lock`` sends ``signum`` to
    this process as the lock is awaited (a Ctrl-C while another run holds the folder)."""
    from fluxpilot.experiments.runs import RunFolder

    lock = RunFolder.lock

    def install(signum=signal.SIGINT):
        @contextlib.contextmanager
        def awaited(self):
            os.kill(os.getpid(), signum)
            with lock(self) as held:
                yield held

        monkeypatch.setattr(RunFolder, "lock", awaited)

    return install
