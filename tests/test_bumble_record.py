"""``uwb2mav record`` through the bumble transport against simulated peripherals on a LocalLink."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest

from sitl.networks import compound_network
from uwb2mav.commands.inspect import decode_recording
from uwb2mav.io.recording import RecordingReader, RecordingWriter
from uwb2mav.io.sources import open_source
from uwb2mav.network import save_network

from .conftest import uwb2mav_cmd


def test_record_four_tags_ten_seconds(tmp_path: Path) -> None:
    net = save_network(compound_network(4), tmp_path / "net.toml")
    out = tmp_path / "s.jsonl"
    proc = subprocess.run(uwb2mav_cmd("record", "--network", str(net), "--out", str(out), "--duration", "10",
                                      "--source", "simble://square?seed=2", "--quiet"),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    reader = RecordingReader(out)
    decoder, ranges = decode_recording(reader, compound_network(4))
    assert len(decoder.stats) == 4
    for s in decoder.stats.values():
        assert abs(s.rate_hz - 10.0) <= 0.5, s.rate_hz
        assert s.decode_errors == 0
        # none lost while streaming: a gap in the arrival times alone can be this machine's scheduling (the
        # peripherals and the recorder share one process and two busy cores), and the notifications come late
        assert s.count >= 20 and s.count == pytest.approx(10.0 * s.span_s + 1, abs=2)
        assert all(length < 2.0 for _, length in s.gaps), s.gaps


def test_recording_replays_to_the_same_ranges(tmp_path: Path) -> None:
    net = compound_network(4)
    out = tmp_path / "s.jsonl"
    live = []
    with RecordingWriter(out, net) as writer:
        source = open_source("simble://square?seed=3", net, tap=writer.write)
        try:
            deadline = time.monotonic() + 30.0
            while len(live) <= 200:
                assert time.monotonic() < deadline
                live.extend(source.recv(0.1))
        finally:
            source.close()
    with open_source(f"replay://{out}?speed=max", net) as replay:
        replayed = [r for batch in replay for r in batch]
    assert len(live) > 200 and replayed == live
