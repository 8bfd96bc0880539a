"""The cores a process may use, in one place.

`usable_cores` is the one source of truth: the affinity this process was started with (an
outer ``taskset``, a cgroup's cpuset, ``ppor run``'s placement of its children) where the
platform has one, else every core. Whatever picks cores asks it: ``ppor run``'s loop core,
the actor's bus, the benchmarks. A caller that deliberately places work outside it (``ppor
run`` keeps the actor's bus off the loop's core, on cores the actor itself is not given)
passes those cores explicitly, as ``--bus-cores``, and `parse_cores` checks them against
`machine_cores`, the only other set.
"""

from __future__ import annotations

import os

from ppor.errors import PporError


def usable_cores() -> frozenset[int]:
    """The cores this process may run on: its affinity, or every core without one."""
    if hasattr(os, "sched_getaffinity"):
        return frozenset(os.sched_getaffinity(0))
    return machine_cores()


def machine_cores() -> frozenset[int]:
    """Every core of the machine, whatever this process may use: only for checking cores
    that a caller names on purpose outside its own affinity."""
    return frozenset(range(os.cpu_count() or 1))


def check_core(core: int, what: str) -> None:
    """Refuse a core this process may not use (absent, or outside its ``taskset``)."""
    cores = usable_cores()
    if core not in cores:
        raise PporError(f"{what} {core}: this process may use cores {format_cores(cores)}")


def parse_cores(spec: str, what: str) -> frozenset[int]:
    """``0-2,5`` -> {0, 1, 2, 5}; refused (one line) if malformed or not on this machine."""
    cores: set[int] = set()
    try:
        for part in spec.split(","):
            lo, _, hi = part.strip().partition("-")
            first, last = int(lo), int(hi or lo)
            if first < 0 or last < first:
                raise ValueError
            cores.update(range(first, last + 1))
    except ValueError:
        raise PporError(f"{what} {spec!r}: core numbers and ranges, e.g. 0-2,5") from None
    absent = cores - machine_cores()
    if absent:
        raise PporError(f"{what} {spec!r}: no core {format_cores(absent)} on this machine")
    return frozenset(cores)


def format_cores(cores: frozenset[int] | set[int]) -> str:
    """{0, 1, 2, 5} -> ``0-2,5``: the spelling `parse_cores` reads."""
    runs: list[str] = []
    for c in sorted(cores):
        if runs and runs[-1].split("-")[-1] == str(c - 1):
            runs[-1] = f"{runs[-1].split('-')[0]}-{c}"
        else:
            runs.append(str(c))
    return ",".join(runs)
