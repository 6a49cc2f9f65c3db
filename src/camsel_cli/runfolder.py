"""What a take's run folder (`camsel launch --out`) says about the take while it runs: its
router, run id and operator's credentials, in the ``router.json`` that launch writes there."""

from __future__ import annotations

import json
from pathlib import Path

from camsel import wire

ROUTER_JSON = "router.json"


def take_router(run_dir: Path) -> tuple[str, str, str | None] | None:
    """(endpoint, run id, the operator's credentials file or None on an open take) from
    ``run_dir``'s router.json; None if there is none, or it is unreadable or malformed."""
    try:
        info = json.loads((run_dir / ROUTER_JSON).read_text())
        return str(info["endpoint"]), wire.check_run(str(info["run"])), info.get("auth")
    except (OSError, ValueError, KeyError, TypeError):
        return None
