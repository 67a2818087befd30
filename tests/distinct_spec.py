"""Distinct places first, written out for positions on a line: the specification that
``model.rerank.distinct_places`` and the service's ``min_separation_m`` are checked against, kept apart
from the code under test."""


def greedy_distinct(xs: list[float], r: float) -> list[int]:
    """Walking down ``xs`` (best first), keep a hit farther than ``r`` from every kept one; kept, then the
    rest, each in their order."""
    kept: list[int] = []
    rest: list[int] = []
    for i, x in enumerate(xs):
        (rest if any(abs(x - xs[j]) <= r for j in kept) else kept).append(i)
    return kept + rest
