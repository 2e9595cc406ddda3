"""Comparing two runs' records number for number, timing metrics aside (resume tests)."""

import math

from casrl.sinks import TIMING_METRICS


def numbers(records):
    return [
        (r["phase"], r["episode"], r["cell"], {k: v for k, v in r["metrics"].items() if k not in TIMING_METRICS})
        for r in records
    ]


def assert_same_numbers(a, b):
    """``a`` and ``b`` are record lists; every non-timing metric must match exactly (NaN == NaN)."""
    a, b = numbers(a), numbers(b)
    assert len(a) == len(b)
    for (pa, ea, ca, ma), (pb, eb, cb, mb) in zip(a, b):
        assert (pa, ea, ca) == (pb, eb, cb) and ma.keys() == mb.keys()
        for k in ma:
            assert (math.isnan(ma[k]) and math.isnan(mb[k])) or ma[k] == mb[k], (pa, ea, k, ma[k], mb[k])
