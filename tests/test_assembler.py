from __future__ import annotations

import pytest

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
