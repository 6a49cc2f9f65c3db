"""camsel.trust.FrameGate counts from when the newest frame was due, not from when it arrived:
under overload the sim skips frames and a loaded receiver gets a frame many periods late, and
the next real frame must still pass."""

from camsel.trust import AHEAD_SLACK, FrameGate

MS = 1_000_000


def test_a_late_delivered_frame_does_not_refuse_the_next_real_one() -> None:
    # 300 Hz: frame 12 due at 40 ms, delivered 100 ms late; the sim skipped 13..20 (in flight)
    # and sends frame 21 at its due time, 70 ms, which arrives on time.
    period = 1e3 / 300 * MS
    gate = FrameGate(frames=600, rate_hz=300.0, slack=AHEAD_SLACK)
    assert gate.admit(12, int(12 * period + 100 * MS), due_ns=int(12 * period))
    assert gate.admit(21, int(21 * period + 1 * MS), due_ns=int(21 * period))
    # Counted from its delivery instead, 21 is more than the slack past what 300 Hz allows:
    late = FrameGate(frames=600, rate_hz=300.0, slack=AHEAD_SLACK)
    assert late.admit(12, int(12 * period + 100 * MS))
    assert not late.admit(21, int(21 * period + 1 * MS))


def test_a_forged_due_time_in_the_future_does_not_widen_the_bound() -> None:
    gate = FrameGate(frames=10**6, rate_hz=100.0, slack=AHEAD_SLACK)
    assert gate.admit(5, 50 * MS, due_ns=50 * MS)
    assert gate.admit(5 + AHEAD_SLACK, 51 * MS, due_ns=10**15)  # within the slack, due far ahead
    # The newest counts from when it arrived (51 ms), not from its claimed due time.
    assert gate.limit(61 * MS) == 5 + 2 * AHEAD_SLACK + 1
