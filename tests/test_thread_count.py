"""engine.thread_count.AdaptiveThreads: which count it runs each piece at, from synthetic paces.

Pure bookkeeping, so tested on made-up timings: the machine's own switching between a second
thread worth 0.62x and one worth 1.9x (docs/performance.md) is what it is for, and
tests/test_determinism.py checks that switching leaves the numbers as they are.
"""
import pytest

from engine.thread_count import AdaptiveThreads


def drive(tuner, pace_of, seconds):
    """Run pieces of 1,000 steps for ``seconds`` of stepping, each at the pace ``pace_of(threads)``
    (s per step); the counts each piece ran at."""
    counts, spent = [], 0.0
    while spent < seconds:
        threads = tuner.threads()
        took = 1000 * pace_of(threads)
        tuner.record(threads, 1000, took)
        counts.append(threads)
        spent += took
    return counts


def test_it_stays_at_the_largest_count_where_that_is_fastest_and_probes_once_a_minute_after_the_first():
    tuner = AdaptiveThreads(2, probe_every_s=60.0, probe_s=1.0)
    counts = drive(tuner, {1: 200e-6, 2: 140e-6}.get, 600.0)       # 0.2 s pieces at 1, 0.14 s at 2
    assert tuner.current == 2 and tuner.switches == []
    # ten minutes: about ten probes of 1 s at one thread (5 pieces of 0.2 s each), the rest at two
    probes = sum(1 for c in counts if c == 1) / 5
    assert 9 <= probes <= 10, probes
    assert sum(1000 * 200e-6 for c in counts if c == 1) / 600.0 < 0.02     # under 2 % of the time probing
    assert 5.0 <= counts.index(1) * 0.14 <= 5.2          # the first probe after first_probe_s (5 s)


def test_it_moves_to_one_thread_when_two_turn_slow_and_back_when_they_recover():
    tuner = AdaptiveThreads(2, probe_every_s=60.0, probe_s=1.0)
    drive(tuner, {1: 200e-6, 2: 140e-6}.get, 120.0)
    assert tuner.current == 2
    drive(tuner, {1: 200e-6, 2: 400e-6}.get, 130.0)                  # the machine's slow minutes
    assert tuner.current == 1 and tuner.switches == [(2, 1)]
    drive(tuner, {1: 200e-6, 2: 140e-6}.get, 130.0)
    assert tuner.current == 2 and tuner.switches == [(2, 1), (1, 2)]


def test_a_probe_within_the_margin_does_not_switch():
    tuner = AdaptiveThreads(2, probe_every_s=10.0, probe_s=1.0, margin=0.1)
    drive(tuner, {1: 190e-6, 2: 200e-6}.get, 200.0)                  # one thread 5 % faster: noise
    assert tuner.current == 2 and tuner.switches == []
    drive(tuner, {1: 170e-6, 2: 200e-6}.get, 30.0)                   # 15 %: a switch
    assert tuner.current == 1


def test_on_many_cores_it_probes_half_and_double_the_count():
    tuner = AdaptiveThreads(8, probe_every_s=10.0, probe_s=1.0)
    pace = {8: 100e-6, 4: 60e-6, 2: 80e-6, 1: 150e-6}.get
    drive(tuner, pace, 200.0)
    assert tuner.current == 4 and tuner.switches[0] == (8, 4)       # 2 is slower than 4: it stays
    assert tuner.most == 8 and all(t in (8, 4, 2) for pair in tuner.switches for t in pair)


def test_one_thread_is_never_probed_away_from():
    tuner = AdaptiveThreads(1, probe_every_s=0.0, probe_s=0.0)
    assert set(drive(tuner, lambda t: 1e-4, 10.0)) == {1} and tuner.switches == []
    with pytest.raises(ValueError, match="most: at least one thread"):
        AdaptiveThreads(0)
