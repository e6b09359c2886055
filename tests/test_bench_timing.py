"""benchmarks/_timing.py, the one timing helper every benchmark script shares."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import _timing  # noqa: E402


def test_alternate_times_every_variant_once_per_round_and_rotates_the_order():
    calls = []
    fns = {n: (lambda n=n: calls.append(n)) for n in "abc"}
    times = _timing.alternate(fns, rounds=4, warmup=1)
    assert {n: len(t) for n, t in times.items()} == {"a": 4, "b": 4, "c": 4}
    assert calls[:3] == ["a", "b", "c"]  # the warm-up round
    rounds = [calls[3 + 3 * r: 6 + 3 * r] for r in range(4)]
    assert rounds == [["a", "b", "c"], ["b", "c", "a"], ["c", "a", "b"], ["a", "b", "c"]]
    assert all(t >= 0 for ts in times.values() for t in ts)


def test_ratio_medians_is_the_median_of_per_round_ratios_not_a_ratio_of_medians():
    times = {"base": [1.0, 5.0, 6.0], "x": [2.0, 4.0, 100.0]}
    r = _timing.ratio_medians(times, "base")
    assert r["base"] == 1.0
    assert r["x"] == 2.0  # per round 2.0, 0.8, 16.7; the ratio of the medians would be 4 / 5 = 0.8


def test_median_ms_runs_the_warmup_untimed_and_reports_milliseconds():
    n = []
    ms = _timing.median_ms(lambda: n.append(1), steps=5, warmup=2)
    assert len(n) == 7
    assert 0 <= ms < 1000


def test_load_and_machine_describe_this_host():
    la = _timing.load_average()
    assert len(la) in (0, 3)
    line = _timing.load_line()
    assert line.startswith("load ")
    m = _timing.machine()
    assert m["cores"] >= 1 and m["python"].count(".") == 2
    assert str(m["cores"]) in _timing.machine_line()
