"""camsel_cli.signals.StopSignals: a stop signal is seen whether it comes before or during the
wait, and the previous handlers come back."""

import os
import signal
import threading

from camsel_cli.signals import StopSignals


def test_a_signal_before_the_wait_is_not_lost():
    with StopSignals() as stop:
        assert not stop.wait(0)
        signal.raise_signal(signal.SIGTERM)
        assert stop.wait(0) and stop.signum == signal.SIGTERM


def test_a_signal_during_the_wait_ends_it():
    with StopSignals() as stop:
        t = threading.Thread(target=os.kill, args=(os.getpid(), signal.SIGINT))
        t.start()
        assert stop.wait(30.0)  # no limit needed: the thread's signal ends it
        t.join()
        assert stop.signum == signal.SIGINT


def test_many_signals_fill_no_pipe_and_the_handlers_come_back():
    before = signal.getsignal(signal.SIGTERM)
    with StopSignals() as stop:
        for _ in range(100_000):  # more bytes than a pipe holds (64 KiB on Linux)
            stop._handle(signal.SIGTERM, None)
        assert stop.wait(0)
    assert signal.getsignal(signal.SIGTERM) is before
