"""Which real-time frames go out (SPEC §10; docs/protocol.md §6): the sim's admission model.

:class:`Admission` is fed with the round trips of the trees that came back and decides, before a
frame is rendered, whether it is sent or skipped (``in_flight``, ``predicted_late``) and which
latency budget it carries on the wire. Pure bookkeeping over ns timestamps: no I/O, no clock.
"""

from __future__ import annotations

import numpy as np

from camsel.runspec import DEADLINE_FRACTION

# A lone frame under overload (Admission.frame_budget): its wire budget is this many measured
# round trips, at most LONE_CAP take budgets (a frame in flight longer than 10 budgets is given up);
# DEADLINE_SHARE: the coordinator's default deadline share of a budget, below which a round trip
# still fits the take's own budget.
LONE_MARGIN, LONE_CAP, DEADLINE_SHARE = 3.0, 8.0, DEADLINE_FRACTION


class Admission:
    """Whether a real-time frame goes out: its tree can come back whole within the budget
    (SPEC §10; docs/protocol.md §6).

    Fed with every tree the sim gets: its round trip (frame sent → tree in, ns) and whether it
    came *in time* (whole — no camera missing but those down, no partial row — and by due +
    budget). Two limits, and a frame with nothing in flight always goes (the take never sends
    less than lock-step would, however slow one frame is):

    * a window of frames in flight, ``window`` (1 … ``max_in_flight`` = max(1, ⌊budget /
      period⌋)): + 1/window for a tree in time, × ``cut`` for one that was not (at most once
      per round trip: not again for frames sent before the last cut), so the take carries as
      many frames at once as the machine turns into whole trees → ``"in_flight"``;
    * a prediction: a first-in first-out model of the pipeline with ``lone`` = the median of the
      last ``samples`` round trips (a tree not in time counts as one period past its budget at
      least) and ``spacing`` = an exponential mean of the time between two trees whose frames
      were in flight together (halved for each second without such a pair, so a second frame is
      tried again after the load eased). A frame sent at ``send`` is predicted back at
      ``max(send + lone, back(youngest in flight) + spacing)`` (back(f): f's own prediction, at
      least the decision's time); past due + budget → ``"predicted_late"``.
    """

    def __init__(self, budget_ns: int, period_ns: int, samples: int = 9,
                 spacing_weight: float = 0.2, cut: float = 0.75) -> None:
        self.budget_ns, self.period_ns = int(budget_ns), int(period_ns)
        self.max_in_flight = max(1, self.budget_ns // self.period_ns)
        self.window, self.cut = float(self.max_in_flight), float(cut)
        self._cut_at = 0  # when the window was last halved
        self._rt: list[int] = []
        self.samples, self.weight = int(samples), float(spacing_weight)
        self.lone: int | None = None
        self._spacing = 0.0
        self._spacing_at = 0  # when spacing was last measured
        self._last_rx = 0
        self.back: dict[int, int] = {}  # in-flight frame → when its tree is predicted in

    def spacing(self, now: int) -> float:
        idle_s = max(0, now - self._spacing_at) / 1e9
        return self._spacing * 0.5 ** idle_s

    def _predict(self, send: int, ahead: list[int], at: int) -> int:
        lone = self.lone or 0
        if not ahead:
            return send + lone
        back = max(self.back.get(max(ahead), at), at)  # an overdue frame: at least until `at`
        return int(max(send + lone, back + self.spacing(at)))

    def decide(self, due: int, at: int, now: int, render_ns: int, in_flight: set[int]) -> str | None:
        """The skip reason of a frame due at ``due`` decided for time ``at`` (= ``now``, or its
        due time when deciding ahead: frames predicted back by then count as back), sent after
        ``render_ns`` more; None: send it."""
        ahead = [f for f in in_flight if not now < self.back.get(f, 0) <= at]
        if not ahead:
            return None
        if len(ahead) >= min(self.max_in_flight, int(self.window)):
            return "in_flight"
        if self.lone is None:
            return None  # nothing measured yet
        if self._predict(at + render_ns, ahead, at) > due + self.budget_ns:
            return "predicted_late"
        return None

    def frame_budget(self, in_flight: set[int]) -> int:
        """The budget frame t carries on the wire, from which the cameras' table wait and the
        coordinator's deadline are fractions: the take's budget, except for a frame sent alone
        while round trips exceed that budget (overload). That frame gets ``LONE_MARGIN`` × the
        measured round trip (at most ``LONE_CAP`` × the budget), so it comes back as a whole
        tree, late, instead of a tree cut at a deadline it could not make; it is still judged
        against the take's budget."""
        if in_flight or self.lone is None or self.lone <= self.budget_ns * DEADLINE_SHARE:
            return self.budget_ns
        return int(min(LONE_CAP * self.budget_ns, max(self.budget_ns, LONE_MARGIN * self.lone)))

    def sent(self, t: int, pub: int, in_flight: set[int]) -> None:
        """Frame t went out at ``pub``; ``in_flight`` the frames in flight before it."""
        if len(self.back) > 4 * self.max_in_flight + 16:  # frames given up: forget them
            self.back = {f: b for f, b in self.back.items() if f in in_flight}
        self.back[t] = self._predict(pub, [f for f in in_flight if f != t], pub)

    def tree(self, t: int, pub: int, rx: int, due: int, whole: bool = True) -> None:
        """Frame t's tree came in at ``rx`` (it was due at ``due``, sent at ``pub``); ``whole``:
        no camera missing (but those down) and no partial row."""
        self.back.pop(t, None)
        in_time = whole and rx <= due + self.budget_ns
        if in_time:
            self.window = min(float(self.max_in_flight), self.window + 1.0 / self.window)
        elif pub >= self._cut_at:  # sent after the last cut: this window did not carry it
            self.window, self._cut_at = max(1.0, self.window * self.cut), rx
        rt = rx - pub if whole else max(rx - pub, due + self.budget_ns + self.period_ns - pub)
        self._rt.append(rt)
        if len(self._rt) > self.samples:
            del self._rt[0]
        self.lone = int(np.median(self._rt))
        if self._last_rx and pub < self._last_rx < rx:  # in flight when the previous tree came
            gap = rx - self._last_rx
            self._spacing = gap if self._spacing_at == 0 else \
                (1 - self.weight) * self.spacing(rx) + self.weight * gap
            self._spacing_at = rx
        self._last_rx = max(self._last_rx, rx)
