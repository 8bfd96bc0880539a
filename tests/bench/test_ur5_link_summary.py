"""bench ur5-link's stop verdict: per-kind quantiles, and a verdict that can fail."""

from __future__ import annotations

import pytest

from ppor.bench.ur5_link import STOP_TARGET_MS, run_ur5_link_bench, stop_summary


def test_the_worst_end_to_end_stop_decides_and_an_unanswered_fault_fails() -> None:
    own = {"protective stop": [0.0002, 0.0003]}
    fast = {"protective stop": [0.0004, 0.0005], "e-stop": [0.0003]}
    got = stop_summary(fast, own)
    assert got["stop_response_within_target"] and got["stop_response_max_ms"] == 0.5
    q = got["stop_response_ms"]["protective stop"]
    assert (q["n"], q["missed"], q["p50"], q["max"]) == (2, 0, 0.45, 0.5)
    assert got["stop_latency_ms"]["protective stop"]["max"] == 0.3
    late = stop_summary({**fast, "malformed": [0.0002, (STOP_TARGET_MS + 0.1) / 1000]}, own)
    assert not late["stop_response_within_target"]
    assert late["stop_response_max_ms"] == STOP_TARGET_MS + 0.1
    lost = stop_summary({**fast, "stale stream": [0.0002, None]}, own)
    assert not lost["stop_response_within_target"] and lost["stop_response_max_ms"] is None
    assert lost["stop_response_ms"]["stale stream"]["missed"] == 1


@pytest.mark.slow
@pytest.mark.parametrize(("firmware", "state"), [("3.5", "realtime"), ("5.12", "rtde")])
def test_the_bench_answers_every_injected_fault_of_every_kind(firmware: str, state: str) -> None:
    result = run_ur5_link_bench(200, firmware=firmware, state=state, fault_repeats=2)
    response, own = result["stop_response_ms"], result["stop_latency_ms"]
    assert set(response) == set(own) == {"protective stop", "stale stream", "malformed", "e-stop"}
    for name in response:
        n = 1 if name == "e-stop" else 2
        assert (response[name]["n"], response[name]["missed"]) == (n, 0), (name, response[name])
        assert (own[name]["n"], own[name]["missed"]) == (n, 0), (name, own[name])
        assert 0 < own[name]["max"] and 0 < response[name]["max"]
    worst = max(q["max"] for q in response.values())
    assert result["stop_response_max_ms"] == worst
    assert result["stop_response_within_target"] == (worst <= STOP_TARGET_MS)
