"""A run folder's identity: the run id is stored in the folder, not derived from its name.

So a copied or moved run folder keeps its run id, and with it its replay log (whose records
carry the run id and are refused under another one). Every process that owns a run folder
claims it: the first claim writes ``run.json``, a later claim under another id is refused.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ppor.errors import PporError
from ppor.protocol.keys import ID_RE

DEFAULT_RUN = "main"  # what `ppor run`, `ppor status` and the processes use when not told
RUN_FILE = "run.json"


def stored_run_id(folder: Path) -> str | None:
    """The run id saved in ``folder``, or None for a new folder."""
    path = Path(folder) / RUN_FILE
    if not path.exists():
        return None
    try:
        run = json.loads(path.read_text())["run"]
    except (ValueError, KeyError, TypeError) as exc:
        raise PporError(f"{path} is damaged ({exc!r}); it should hold the run id") from None
    if not isinstance(run, str) or not ID_RE.fullmatch(run):
        raise PporError(f"{path} holds a bad run id {run!r}")
    return run


def _create_once(folder: Path, run: str) -> None:
    """Write run.json whole and only if absent, so that processes starting together on one
    folder never read a half-written file, and the first claim wins."""
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f".{RUN_FILE}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps({"run": run}) + "\n")
    try:
        os.link(tmp, folder / RUN_FILE)
    except FileExistsError:
        pass
    finally:
        tmp.unlink(missing_ok=True)


def claim_run_folder(folder: Path, run: str) -> None:
    """Mark ``folder`` as run ``run``'s; refuse it when it already belongs to another run."""
    if not ID_RE.fullmatch(run):
        raise PporError(f"bad run id {run!r}: it must match {ID_RE.pattern}")
    saved = stored_run_id(folder)
    if saved is None:
        _create_once(Path(folder), run)
        saved = stored_run_id(folder)  # another process may have claimed it first
    if saved != run:
        raise PporError(
            f"{folder} belongs to run {saved!r}, not {run!r}: pass --run {saved} to continue it"
        )
