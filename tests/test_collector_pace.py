"""The real-time loops' garbage-collector pacing (quadmpc.mavlink_transport.CollectorPace): the
automatic collector is off while a loop flies, and each generation is collected on the loop's
own schedule, after its answers. Independent answer: the interpreter's own collection counts."""

from __future__ import annotations

import gc

from quadmpc.mavlink_transport import CollectorPace


def collections() -> list[int]:
    return [generation["collections"] for generation in gc.get_stats()]


class Cycle:
    """An object in a reference cycle: only the cyclic collector frees it."""

    def __init__(self) -> None:
        self.me = self


def test_allocations_never_trigger_a_collection_while_paced() -> None:
    assert gc.isenabled()
    pace = CollectorPace()
    try:
        before = collections()
        garbage = [Cycle() for _ in range(20_000)]  # far past the young generation's threshold
        del garbage
        assert collections() == before
    finally:
        pace.close()
    assert gc.isenabled()


def test_each_generation_is_collected_on_the_loops_schedule() -> None:
    pace = CollectorPace()
    try:
        before = collections()
        for _ in range(CollectorPace.OLD_EVERY):
            pace.after_answer()
        after = collections()
    finally:
        pace.close()
    old = 1
    middle = CollectorPace.OLD_EVERY // CollectorPace.MIDDLE_EVERY - old
    young = CollectorPace.OLD_EVERY - middle - old
    # A collection of generation g counts for g only (CPython counts the oldest one collected).
    assert [a - b for a, b in zip(after, before, strict=True)] == [young, middle, old]


def test_cycles_made_between_answers_are_freed_by_the_next_one() -> None:
    pace = CollectorPace()
    try:
        gc.collect()
        counted = len(gc.get_objects(generation=0))
        cycles = [Cycle() for _ in range(1_000)]
        del cycles
        assert len(gc.get_objects(generation=0)) >= counted + 1_000  # still there: no collection ran
        pace.after_answer()
        assert len(gc.get_objects(generation=0)) < counted + 10
    finally:
        pace.close()
