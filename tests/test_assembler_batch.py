"""``FrameAssembler.push_all`` (one notification's ranges in one call) against ``push`` one range
at a time: the same frames, in the same order, and the same counts of unknown and late ranges."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from uwb2mav.network import Device, Network, Node
from uwb2mav.ranges import Range
from uwb2mav.solver.assembler import FrameAssembler

TAGS, ANCHORS = (0x1A01, 0x1B01, 0x1C01), (0x1A00, 0x1B00, 0x1C00, 0x9999)
"""Three compound nodes' tags and anchors, and an anchor the network does not know."""


def _network() -> Network:
    nodes = [Node(k, f"n{k}", (Device(f"t{k}", "tag", TAGS[k], f"AA:BB:CC:DD:EE:0{k}"),
                               Device(f"a{k}", "anchor", ANCHORS[k], None))) for k in range(3)]
    return Network(nodes)


notes = st.lists(st.tuples(st.floats(0.0, 0.05), st.sampled_from(TAGS),
                           st.lists(st.tuples(st.sampled_from(ANCHORS), st.floats(0.1, 30.0)), max_size=5)),
                 max_size=60)
"""Notifications: time step to the one before (seconds, 0 repeats a time), tag, entries."""


@settings(max_examples=200, deadline=None)
@given(notes=notes, back=st.lists(st.integers(0, 59), max_size=4))
def test_push_all_is_push_one_by_one(notes: list, back: list[int]) -> None:
    network = _network()
    one, many = FrameAssembler(network, 0.1, 0.15), FrameAssembler(network, 0.1, 0.15)
    t, batches = 1.0, []
    for k, (step, tag, entries) in enumerate(notes):
        t += step
        when = t - 0.3 if k in back else t  # a few notifications late, out of order
        batches.append([Range(when, tag, anchor, d, 100) for anchor, d in entries])
    by_one = [f for batch in batches for r in batch for f in one.push(r)]
    by_batch = [f for batch in batches for f in many.push_all(batch)]
    assert by_batch == by_one
    assert (many.unknown_pairs, many.late_ranges, many._index) == (one.unknown_pairs, one.late_ranges, one._index)
