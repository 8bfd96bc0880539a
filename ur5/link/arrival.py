"""When bytes reached a socket: the kernel's receive stamp, on the monotonic clock.

A reader that wakes late (a loaded host, an idle virtual CPU halted to its hypervisor) reads
a command or a state packet after it arrived; its own clock then says the wrong time. Linux
stamps each received segment (``SO_TIMESTAMPNS``, CLOCK_REALTIME); :func:`arrival_time`
moves that stamp to the monotonic clock by the two clocks' offset at the read. Both ends of
the UR link use it: the emulator to stamp a command when it reached the controller, the link
to tell how late it woke for a state it was waiting for.
"""

from __future__ import annotations

import socket
import time

__all__ = ["STAMP_SPACE", "SO_TIMESTAMPNS", "arrival_time", "stamp_arrivals"]

# Linux's SO_TIMESTAMPNS (Python does not name it); SCM_TIMESTAMPNS has the same number
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
STAMP_SPACE = socket.CMSG_SPACE(16)  # one struct timespec, for recvmsg's ancillary buffer


def stamp_arrivals(sock: socket.socket) -> bool:
    """Ask the kernel to stamp what ``sock`` receives; False where it cannot."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def arrival_time(ancdata: list[tuple[int, int, bytes]], now: float) -> float:
    """When the bytes of one ``recvmsg`` reached the socket (monotonic s; the newest
    segment's stamp), never after ``now``; ``now`` where the kernel gave no stamp."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = int.from_bytes(data[:8], "little"), int.from_bytes(data[8:16], "little")
            offset = time.time_ns() - time.monotonic_ns()
            return min(now, (sec * 1_000_000_000 + nsec - offset) / 1e9)
    return now
