"""FeedWatch: two feeds of one tracker are told from one feed that restarts (contract §5)."""

from __future__ import annotations

from tracker_homing.core.feed_watch import DUPLICATE_WINDOW_S, FeedWatch


def test_one_feed_in_order_is_never_out_of_order() -> None:
    watch = FeedWatch()
    changes = [watch.observe(seq, 100.0 + seq * 1e-3, "a", seq * 1e-3) for seq in range(5000)]
    assert changes == [None] * 5000
    assert (watch.out_of_order, watch.duplicates, watch.duplicate) == (0, 0, False)


def test_a_feeder_restart_counts_once_and_is_not_a_second_feed() -> None:
    """The restarted feeder numbers from 0 again and has a new Zenoh id: one out-of-order
    sample, however soon the next samples come."""
    watch = FeedWatch()
    for seq in range(1000):
        assert watch.observe(seq, 100.0 + seq * 1e-3, "old", seq * 1e-3) is None
    for seq in range(1000):
        assert watch.observe(seq, 101.5 + seq * 1e-3, "new", 1.5 + seq * 1e-3) is None
    assert (watch.out_of_order, watch.duplicates, watch.duplicate) == (1, 0, False)


def test_two_feeds_interleaved_by_seq_are_a_duplicate_until_one_stops() -> None:
    watch = FeedWatch()
    changes = []
    now = 0.0
    for i in range(200):  # feed A counts from 5000, feed B from 0; no stamps, no source
        now += 1e-3
        changes.append(watch.observe(5000 + i if i % 2 else i, None, None, now))
    assert changes.count("duplicate") == 1 and "single" not in changes
    assert watch.duplicate and watch.duplicates == 1 and watch.out_of_order >= 99
    assert watch.tick(now + DUPLICATE_WINDOW_S - 0.01) is None  # not yet
    for i in range(10):  # feed B alone again, in order
        assert watch.observe(5200 + i, None, None, now + 1.0 + i * 1e-3) is None
    assert watch.tick(now + DUPLICATE_WINDOW_S + 0.1) == "single"
    assert not watch.duplicate and watch.tick(now + 100.0) is None


def test_stamps_going_back_or_two_sources_tell_two_feeds_without_seq() -> None:
    by_stamp, by_source = FeedWatch(), FeedWatch()
    stamps = [100.0, 100.0005, 100.001, 100.0002, 100.002, 100.0004]  # two clocks interleaved
    assert [by_stamp.observe(None, t, None, i * 0.1) for i, t in enumerate(stamps)] == [
        None, None, None, None, None, "duplicate",
    ]  # fmt: skip
    sources = ["a", "a", "b", "a", "b"]  # b is new: no sign yet; a and b back: two feeds
    assert [by_source.observe(None, None, s, i * 0.1) for i, s in enumerate(sources)] == [
        None, None, None, None, "duplicate",
    ]  # fmt: skip


def test_a_new_sender_each_moment_is_not_out_of_order() -> None:
    """A router restarted twice within a second stamps samples with a new id each time; the
    feed itself stays in order."""
    watch = FeedWatch()
    for i in range(300):
        assert watch.observe(i, 100.0 + i * 1e-3, f"router{i // 100}", i * 1e-3) is None
    assert watch.out_of_order == 0


def test_out_of_order_samples_further_apart_than_the_window_are_restarts() -> None:
    watch = FeedWatch()
    now = 0.0
    for restart in range(3):  # a feeder restarting every 6 s
        for seq in range(100):
            now += 0.06
            assert watch.observe(seq, None, f"run{restart}", now) is None
    assert (watch.out_of_order, watch.duplicates) == (2, 0)
