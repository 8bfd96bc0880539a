"""Starting a helper process with ``spawn`` without re-running the parent's ``__main__``.

``spawn`` re-imports the parent's ``__main__`` in the child. For ``ppor`` that is the whole
CLI (about 2 s and 240 MB with torch), and the helpers (the UR5 link process, the actor's
bus process) need none of it. Hiding ``__main__`` while ``Process.start`` runs makes the
child import only the target's own module.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import types
from collections.abc import Iterator

_lock = threading.Lock()


@contextlib.contextmanager
def bare_main() -> Iterator[None]:
    """Hide ``__main__`` for the duration of a ``spawn`` start (one start at a time)."""
    with _lock:
        main = sys.modules.get("__main__")
        sys.modules["__main__"] = types.ModuleType("__main__")
        try:
            yield
        finally:
            if main is not None:
                sys.modules["__main__"] = main
