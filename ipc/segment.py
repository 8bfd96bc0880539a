"""A named shared-memory segment that may be closed while numpy views of it still live.

`multiprocessing.shared_memory.SharedMemory.close` raises BufferError while any view of
its buffer exists, and its finaliser then prints the error at garbage collection. Here a
close with views alive only drops this object's hold: the mapping goes when the last view
does. Unlinking (removing the name) never waits for anyone.
"""

from __future__ import annotations

import contextlib
from multiprocessing import shared_memory


class Segment(shared_memory.SharedMemory):
    """`SharedMemory` whose `close` (and finaliser) tolerate live views."""

    def close(self) -> None:
        with contextlib.suppress(BufferError):
            super().close()

    def __del__(self) -> None:
        with contextlib.suppress(BufferError, OSError):
            super().close()

    def unlink(self) -> None:
        """Remove the name; a name already gone is not an error."""
        with contextlib.suppress(FileNotFoundError):
            super().unlink()
