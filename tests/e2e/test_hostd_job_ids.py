"""Job ids from one hostd are never the same twice: a burst of starts in one second once drew
the same 4 random hex digits (1 in 65536 a pair) and the later start failed on the store."""

from __future__ import annotations

import re

from hostd.jobs import new_job_id


def test_job_ids_drawn_in_a_burst_are_all_different_and_keep_their_form():
    # 3000 in a few milliseconds: with 4 independent hex digits ~68 pairs would be equal.
    ids = [new_job_id() for _ in range(3000)]
    assert len(set(ids)) == len(ids)
    assert all(re.fullmatch(r"\d{8}-\d{6}-[0-9a-f]{4}", i) for i in ids), ids[:3]
