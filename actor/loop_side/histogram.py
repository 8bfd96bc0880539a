"""Fixed-bin histograms of durations: O(1) to add on the RT thread, percentiles on any other.

Adding is a bin index and three integer updates, no allocation; a reader computes
percentiles of the whole run from the counts (a cumulative sum and a search, no sort).
"""

from __future__ import annotations

import numpy as np


class Histogram:
    """Counts of durations in fixed bins: O(1) to add on the RT thread, percentiles of the
    whole run in milliseconds on any thread (no sort, no GIL-heavy work)."""

    def __init__(self, bin_ns: int = 10_000, bins: int = 20_000) -> None:
        self.bin_ns = bin_ns
        self.counts = np.zeros(bins + 1, np.int64)  # the last bin takes everything beyond
        self.n = 0
        self.total_ns = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        k = ns // self.bin_ns
        self.counts[k if k < len(self.counts) - 1 else -1] += 1
        self.n += 1
        self.total_ns += ns
        if ns > self.max_ns:
            self.max_ns = ns

    def quantile_ms(self, q: float) -> float:
        """The upper edge of the bin holding the q-quantile (capped by the maximum), in ms."""
        return self.quantiles_ms(q)[0]

    def quantiles_ms(self, *qs: float) -> list[float]:
        """`quantile_ms` of each q, from one pass over the bins in use (up to the maximum's,
        and only those that count): tens of microseconds, not hundreds."""
        if self.n == 0:
            return [0.0 for _ in qs]
        top = min(self.max_ns // self.bin_ns, len(self.counts) - 1)
        used = np.flatnonzero(self.counts[: top + 1])
        if top < len(self.counts) - 1 and self.counts[-1]:
            used = np.append(used, len(self.counts) - 1)
        cum = np.cumsum(self.counts[used])
        at = np.minimum(np.searchsorted(cum, [q * self.n for q in qs]), len(used) - 1)
        return [min((int(used[i]) + 1) * self.bin_ns, self.max_ns) / 1e6 for i in at]

    def mean_ms(self) -> float:
        return self.total_ns / self.n / 1e6 if self.n else 0.0
