from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwb2mav.ranges import Range
from uwb2mav.solver.assembler import FrameAssembler

T0, T2, T3 = 0x1A01, 0x1C01, 0x1D01
A0, A1 = 0x1A00, 0x1B00


def test_latest_range_within_staleness(paper_network) -> None:
    asm = FrameAssembler(paper_network, period_s=0.1, staleness_s=0.15)
    frames = []
    for r in [Range(1.00, T2, A0, 3.00, 100), Range(1.02, T2, A1, 4.20, 100), Range(1.05, T2, A0, 3.01, 100),
              Range(1.08, T0, A1, 3.00, 100), Range(1.21, T3, A0, 4.24, 100), Range(1.33, T3, A1, 3.0, 100)]:
        frames += asm.push(r)
    assert [round(f.t, 3) for f in frames] == [1.1, 1.2, 1.3]
    first = frames[0]
    assert first.ranges == {(T2, A0): 3.01, (T2, A1): 4.20, (T0, A1): 3.00}
    assert first.ages[(T2, A0)] == pytest.approx(0.05)
    # at 1.3 the tag-2 ranges (1.02, 1.05) are older than 150 ms; tag 0's (1.08) too
    assert set(frames[2].ranges) == {(T3, A0)}
    nodes = asm.node_ranges(first, lambda tag, anchor, d: d - 0.01)
    assert nodes == {(0, 2): pytest.approx(3.0), (1, 2): pytest.approx(4.19), (0, 1): pytest.approx(2.99)}


def test_unknown_and_colocated_pairs_are_counted(paper_network) -> None:
    asm = FrameAssembler(paper_network)
    asm.push(Range(0.0, T0, A0, 0.1, 100))  # the compound node's own anchor
    asm.push(Range(0.0, 0x9999, A0, 1.0, 100))
    assert asm.unknown_pairs == 2
    assert asm.advance(5.0) == []  # nothing ever arrived: no clock yet


def test_long_silence_skips_ahead(paper_network) -> None:
    asm = FrameAssembler(paper_network)
    asm.push(Range(0.0, T2, A0, 3.0, 100))
    frames = asm.push(Range(1000.0, T2, A0, 3.0, 100))
    assert len(frames) <= 101
    assert frames[-1].t <= 1000.0 and frames[-1].index > 9000
    assert all(not f.ranges for f in frames)


def test_node_counts_say_which_pairs_were_ranged_from_one_end() -> None:
    from sitl.networks import compound_network
    from uwb2mav.ranges import Range

    net = compound_network(3)
    assembler = FrameAssembler(net)
    tags = [next(d.uwb_address for d in n.devices if d.role == "tag") for n in net.nodes]
    anchors = [next(d.uwb_address for d in n.devices if d.role == "anchor") for n in net.nodes]
    # node 0's tag ranges nodes 1 and 2; node 1's tag ranges node 0 only: (0, 1) twice, (0, 2) once
    frames = []
    for t in (0.0, 0.2):
        for tag, anchor in ((tags[0], anchors[1]), (tags[0], anchors[2]), (tags[1], anchors[0])):
            frames += assembler.push(Range(t, tag, anchor, 3.0, 100))
    frames += assembler.push(Range(0.45, tags[0], anchors[1], 3.0, 100))
    counts = assembler.node_counts(next(f for f in frames if abs(f.t - 0.3) < 1e-9))
    assert counts == {(0, 1): 2, (0, 2): 1}


def _one_by_one(values: dict, network: object) -> tuple[dict, dict]:
    """Per node pair the device pairs' values summed one by one from 0.0 in the dict's order, over
    their count; and the counts."""
    sums: dict = {}
    for (tag, anchor), v in values.items():
        edge = network.edge(tag, anchor)  # type: ignore[attr-defined]
        if edge is not None:
            acc = sums.setdefault(edge, [0.0, 0])
            acc[0] += v
            acc[1] += 1
    return {e: total / n for e, (total, n) in sums.items()}, {e: n for e, (_, n) in sums.items()}


@settings(max_examples=100, deadline=None)
@given(st.data())
def test_the_folds_of_a_frame_are_the_sums_one_by_one_frame_after_frame(data: st.DataObject) -> None:
    """node_ranges (with and without a correction), node_counts and node_ages, whose plans are made
    once per set of device pairs, against summing each frame's device pairs one by one: the same
    floats and dict order over frames whose device pairs come and go (unknown and co-located pairs
    among them, ages in another order than the ranges)."""
    from sitl.networks import compound_network
    from uwb2mav.solver.assembler import Frame

    net = compound_network(data.draw(st.integers(2, 5)))
    tags = [next(d.uwb_address for d in n.devices if d.role == "tag") for n in net.nodes] + [0x9999]
    anchors = [next(d.uwb_address for d in n.devices if d.role == "anchor") for n in net.nodes]
    keys = [(t, a) for t in tags for a in anchors]
    assembler = FrameAssembler(net)
    value = st.floats(0.0, 50.0)
    for index in range(data.draw(st.integers(1, 8))):
        chosen = data.draw(st.lists(st.sampled_from(keys), unique=True))
        ranges = {k: data.draw(value) for k in chosen}
        order = data.draw(st.permutations(chosen)) if data.draw(st.booleans()) else chosen
        ages = {k: data.draw(st.floats(0.0, 0.15)) for k in order}
        frame = Frame(0.1 * index, index, ranges, ages)
        want, counts = _one_by_one(ranges, net)
        got = assembler.node_ranges(frame)
        assert list(got.items()) == list(want.items())
        assert assembler.node_counts(frame) == counts
        assert list(assembler.node_ages(frame).items()) == list(_one_by_one(ages, net)[0].items())
        corrected = assembler.node_ranges(frame, lambda tag, anchor, d: d * 1.001 - tag % 7 * 1e-3 + anchor % 3)
        want = _one_by_one({(t, a): d * 1.001 - t % 7 * 1e-3 + a % 3 for (t, a), d in ranges.items()}, net)[0]
        assert list(corrected.items()) == list(want.items())
