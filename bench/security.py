"""What a secured take costs: CPU per frame and latency, secured against open, side by side.

  python bench/security.py [--configs N:K:Hz,...] [--frames F] [--repeat R] [--out DIR]

For each configuration (default 8:1:60 and 20:10:120, M = 300 markers) the same real-time take
(`camsel launch`, one seed) runs R times in each mode, alternating open, secured, open, secured
(a drift of the shared machine's load falls on both modes alike): open is `--insecure`; secured is
launch's default (per-role user/password authentication of every link, deny-by-default access
control on the embedded router, and the router's log of each decision read to count refusals,
camsel.denials). Per mode, the median over its runs of: frames kept, end-to-end latency p50/p99,
CPU ms per frame sent (after start-up) in total and by role (the router is the embedded one, in
launch's process), and the messages the router refused (0 in a take nobody attacks). The last row
of each configuration is secured − open. The header gives the machine (cores, CPU model). Nothing
is asserted; bench/README.md has a run's table.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from latency import ROLES, _f, _why, git_state, machine_header, md_table, progress, run_launch, stats

MODES = {"open": ["--insecure"], "secured": []}
COLUMNS = ("N", "K", "Hz", "mode", "runs", "kept %", "e2e p50 ms", "e2e p99 ms",
           "CPU ms/frame", *(f"{r} ms/frame" for r in ROLES), "refused")


def _config(text: str) -> tuple[int, int, float]:
    try:
        n, k, hz = text.split(":")
        return int(n), int(k), float(hz)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N:K:Hz, got {text!r}") from None


def _median(runs: list[dict[str, Any]], get: Any) -> float | None:
    vals = [v for v in (get(r) for r in runs) if v is not None]
    return statistics.median(vals) if vals else None


def summary(runs: list[dict[str, Any]]) -> dict[str, float | None]:
    """Medians over one mode's runs (each a :func:`latency.stats` dict with ``refused``)."""
    out = {"kept": _median(runs, lambda s: s["kept_pct"]), "p50": _median(runs, lambda s: s["p50"]),
           "p99": _median(runs, lambda s: s["p99"]), "cpu": _median(runs, lambda s: s["cpu_total"]),
           "refused": _median(runs, lambda s: s["refused"])}
    for r in ROLES:
        out[r] = _median(runs, lambda s, r=r: s["cpu"][r])
    return out


def _row(head: list[str], mode: str, n_runs: int, s: dict[str, float | None]) -> list[str]:
    return [*head, mode, str(n_runs), _f(s["kept"], ".1f"), _f(s["p50"]), _f(s["p99"]),
            _f(s["cpu"], ".3f"), *(_f(s[r], ".3f") for r in ROLES), _f(s["refused"], ".0f")]


def _diff(a: dict[str, float | None], b: dict[str, float | None]) -> dict[str, float | None]:
    return {k: None if a[k] is None or b[k] is None else a[k] - b[k] for k in a}


def bench(configs: list[tuple[int, int, float]], markers: int, frames: int, repeat: int,
          out: Path, seed: int) -> list[list[str]]:
    """Every configuration's runs, open and secured alternately; the table's rows."""
    t0 = time.monotonic()
    rows = []
    for n, k, hz in configs:
        head = [str(n), str(k), f"{hz:g}"]
        got: dict[str, list[dict[str, Any]]] = {m: [] for m in MODES}
        for i in range(repeat):
            for mode, flags in MODES.items():
                progress(t0, f"N={n} K={k} {hz:g} Hz, {mode}, run {i + 1} of {repeat}")
                try:
                    res = run_launch(out / f"n{n}-k{k}-{hz:g}hz-{mode}-{i}", n, markers, k, frames,
                                     "realtime", seed, hz, extra=flags)
                except Exception as exc:  # noqa: BLE001 — one failed run is a row, not the end
                    progress(t0, f"  failed: {_why(exc)}")
                    continue
                s = stats(res, n)
                s["refused"] = float((res["drops"].get("router") or {}).get("total", 0))
                got[mode].append(s)
        sums = {m: summary(r) for m, r in got.items() if r}
        rows += [_row(head, m, len(got[m]), sums[m]) for m in MODES if m in sums]
        if len(sums) == 2:
            rows.append(_row(head, "secured − open", 0, _diff(sums["secured"], sums["open"])))
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", type=lambda t: [_config(c) for c in t.split(",")],
                   default=[(8, 1, 60.0), (20, 10, 120.0)], help="N:K:Hz,... (default 8:1:60,20:10:120)")
    p.add_argument("--markers", type=int, default=300)
    p.add_argument("--frames", type=int, default=600, help="frames per take (default 600)")
    p.add_argument("--repeat", type=int, default=2, help="runs per mode and configuration (default 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("results/bench-security"))
    a = p.parse_args(argv)
    if a.repeat < 1 or a.frames < 1:
        p.error("--repeat and --frames must be >= 1")
    rows = bench(a.configs, a.markers, a.frames, a.repeat, a.out, a.seed)
    print(machine_header("security: secured against open takes"))
    print(f"# {git_state()}; M = {a.markers}, {a.frames} frames a take, {a.repeat} run(s) per mode, "
          "alternating; medians; CPU after start-up, per frame sent")
    print()
    print(md_table(COLUMNS, rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
