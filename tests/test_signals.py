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


def test_a_signal_taken_by_another_thread_wakes_the_waiting_main_thread():
    """The kernel may give a process's signal to any thread that does not block it: with the
    signals blocked in the main thread, only the other thread can take it, and its C handler's
    wakeup byte must end the main thread's wait."""
    took = threading.Event()

    def other() -> None:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
        took.wait(30.0)

    with StopSignals() as stop:
        t = threading.Thread(target=other)
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
        try:
            t.start()
            os.kill(os.getpid(), signal.SIGTERM)  # only the other thread can take it
            assert stop.wait(30.0) and stop.signum == signal.SIGTERM
        finally:
            took.set()
            t.join()
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def test_the_handlers_and_wakeup_fd_come_back():
    before = signal.getsignal(signal.SIGTERM)
    with StopSignals():
        pass
    assert signal.getsignal(signal.SIGTERM) is before
    assert signal.set_wakeup_fd(-1) == -1
