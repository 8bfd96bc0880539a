"""The bus process's entry point, in a module that imports nothing heavy.

`spawn` pickles the target by reference, so the loop's process imports this module to name
it (``loop_side.bus_handle``, the one import from the loop's side into the bus's): the
bus's own imports (zenoh, the outbox) happen in the child only.
"""

from __future__ import annotations

from typing import Any


def bus_main(*args: Any) -> None:
    """Run `ppor.actor.bus_side.process.bus_main` (in the bus process)."""
    from ppor.actor.bus_side.process import bus_main as main

    main(*args)
