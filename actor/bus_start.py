"""The bus process's entry point, in a module that imports nothing heavy.

`spawn` pickles the target by reference, so the actor process imports this module to name
it: the bus's own imports (zenoh, the outbox) happen in the child only.
"""

from __future__ import annotations

from typing import Any


def bus_main(*args: Any) -> None:
    """Run `ppor.actor.bus.bus_main` (in the bus process)."""
    from ppor.actor.bus import bus_main as main

    main(*args)
