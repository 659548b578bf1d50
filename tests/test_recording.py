from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from uwb2mav.errors import RecordingError
from uwb2mav.io.recording import RecordingReader, RecordingWriter
from uwb2mav.io.sources import CsvRangeSource, open_source, write_range_log
from uwb2mav.ranges import Notification, Range

from .conftest import runqueue_wait_s


def _notes(n: int) -> list[Notification]:
    return [Notification(100.0 + i / 10, 1.7e9 + i / 10, "C4:0B:3A:1D:00:01",
                         bytes.fromhex("0101001bb80b000064")) for i in range(n)]


def test_round_trip(tmp_path: Path, paper_network) -> None:
    path = tmp_path / "s.jsonl"
    with RecordingWriter(path, paper_network) as w:
        for note in _notes(20):
            w.write(note)
    reader = RecordingReader(path)
    assert reader.header["format"] == "uwb2mav-recording"
    assert reader.network_dict["nodes"][0]["name"] == "origin"
    assert list(reader) == _notes(20)


def test_torn_last_line_is_skipped(tmp_path: Path, paper_network) -> None:
    path = tmp_path / "s.jsonl"
    with RecordingWriter(path, paper_network) as w:
        for note in _notes(5):
            w.write(note)
    with path.open("a") as fh:
        fh.write('{"t_wall": 1.0, "t_mono": 2.0, "tag": "C4:0B')
    reader = RecordingReader(path)
    assert len(list(reader)) == 5
    assert reader.torn_tail


def test_malformed_middle_line(tmp_path: Path, paper_network) -> None:
    path = tmp_path / "s.jsonl"
    with RecordingWriter(path, paper_network) as w:
        w.write(_notes(1)[0])
    lines = path.read_text().splitlines(keepends=True)
    path.write_text(lines[0] + '{"t_wall": 1}\n' + lines[1])
    with pytest.raises(RecordingError, match=r"s\.jsonl:2: bad notification fields: expected a notification line"):
        list(RecordingReader(path))
    tolerant = RecordingReader(path, strict=False)
    assert len(list(tolerant)) == 1 and tolerant.bad_lines == 1


def test_unknown_version_refused(tmp_path: Path) -> None:
    path = tmp_path / "s.jsonl"
    path.write_text(json.dumps({"format": "uwb2mav-recording", "version": 99}) + "\n")
    with pytest.raises(RecordingError, match=r"s\.jsonl:1: version: expected one this software .* reads \(1\), got 99"):
        RecordingReader(path)
    path.write_text("hello\n")
    with pytest.raises(RecordingError, match=":1: expected a JSON header"):
        RecordingReader(path)


PAPER_PAIRS = [(0x1A01, 0x1B00), (0x1C01, 0x1A00), (0x1C01, 0x1B00), (0x1D01, 0x1A00), (0x1D01, 0x1B00)]
"""The tag-anchor pairs of examples/paper-square.toml that range two nodes."""


@given(st.lists(st.tuples(st.floats(0, 1e5).map(lambda t: round(t, 6)), st.sampled_from(PAPER_PAIRS),
                          st.integers(1, 300_000).map(lambda v: v / 1000), st.integers(0, 255)), max_size=30))
def test_range_log_round_trip(tmp_path_factory: pytest.TempPathFactory,
                              rows: list[tuple[float, tuple[int, int], float, int]]) -> None:
    ranges = [Range(t, tag, anchor, d, q) for t, (tag, anchor), d, q in sorted(rows, key=lambda r: r[0])]
    path = tmp_path_factory.mktemp("csv") / "r.csv"
    write_range_log(path, ranges)
    assert path.read_text().splitlines()[0] == "t,tag,anchor,distance_m,quality"
    from uwb2mav.network import load_network

    from .conftest import EXAMPLES

    src = CsvRangeSource(path, load_network(EXAMPLES / "paper-square.toml"))
    back = [r for batch in src for r in batch]
    assert back == ranges


def test_range_log_bad_line(tmp_path: Path, paper_network) -> None:
    path = tmp_path / "r.csv"
    path.write_text("t,tag,anchor,distance_m,quality\n0.1,0x1a01,0x1b00,3.0,100\n0.2,0x1a01,zz,3.0,100\n")
    with pytest.raises(RecordingError, match=r"r\.csv:3: bad address: expected UWB addresses like 0x1a2b"):
        list(CsvRangeSource(path, paper_network, strict=True))
    lenient = CsvRangeSource(path, paper_network)
    assert [r for batch in lenient for r in batch] == [Range(0.1, 0x1A01, 0x1B00, 3.0, 100)]
    assert lenient.bad.counts == {"bad address": 1}


def test_replay_source_decodes(tmp_path: Path, paper_network) -> None:
    path = tmp_path / "s.jsonl"
    with RecordingWriter(path, paper_network) as w:
        for note in _notes(10):
            w.write(note)
    with open_source(f"replay://{path}?speed=max", paper_network) as src:
        ranges = [r for batch in src for r in batch]
    assert len(ranges) == 10
    assert ranges[0] == Range(100.0, 0x1A01, 0x1B00, 3.0, 100)


def test_lines_are_read_in_bounded_pieces(tmp_path: Path) -> None:
    import io

    from uwb2mav.io.baddata import read_lines

    class Counting(io.BytesIO):
        largest = 0

        def readline(self, size: int = -1) -> bytes:  # type: ignore[override]
            data = super().readline(size)
            Counting.largest = max(Counting.largest, len(data))
            return data

    stream = Counting(b"short\n" + b"x" * 1_000_000 + b"\nafter\nlast")
    lines = list(read_lines(stream, tmp_path / "f", max_line_bytes=1024))  # type: ignore[arg-type]
    assert [(ln.number, ln.too_long, ln.length) for ln in lines] == [(1, False, 6), (2, True, 1_000_001),
                                                                     (3, False, 6), (4, False, 4)]
    assert len(lines[1].data) == 1024 and Counting.largest <= 1025
    assert lines[3].data == b"last"


def test_excerpts_hold_at_most_200_characters() -> None:
    from uwb2mav.io.baddata import excerpt

    assert excerpt("abc\n") == "'abc'"
    cut = excerpt("é" * 5000)
    assert cut.startswith("'" + "é" * 200 + "'...") and cut.endswith("(5000 characters)")
    assert excerpt(b"\xff\xfeab") == repr("\ufffd\ufffdab")


def test_gzip_recording_reads_like_the_plain_one(tmp_path: Path, paper_network) -> None:
    import gzip

    plain = tmp_path / "s.jsonl"
    with RecordingWriter(plain, paper_network) as w:
        for note in _notes(30):
            w.write(note)
    packed = tmp_path / "s.jsonl.gz"
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    assert list(RecordingReader(packed)) == list(RecordingReader(plain)) == _notes(30)
    torn = tmp_path / "torn.gz"
    torn.write_bytes(gzip.compress(plain.read_bytes())[:-30])  # cut inside the compressed stream
    with pytest.raises(RecordingError, match=r"torn\.gz:\d+: cannot read"):
        list(RecordingReader(torn))


def test_recording_writer_refuses_to_overwrite_unless_asked(tmp_path: Path, paper_network) -> None:
    from uwb2mav.io.recording import OutputExists

    path = tmp_path / "s.jsonl"
    path.write_text("precious\n")
    with pytest.raises(OutputExists, match=r"s\.jsonl: the recording exists; pass --force"):
        RecordingWriter(path, paper_network, overwrite=False)
    assert path.read_text() == "precious\n"
    with pytest.raises(RecordingError, match=r"directory .*missing does not exist"):
        RecordingWriter(tmp_path / "missing" / "s.jsonl", paper_network)


def test_paced_replay_returns_within_the_timeout(tmp_path: Path, paper_network) -> None:
    import time

    from uwb2mav.io.sources import RecordedNotifications

    path = tmp_path / "s.jsonl"
    with RecordingWriter(path, paper_network) as w:
        for note in _notes(3):
            w.write(note)
    notes = RecordedNotifications(path, speed=1e-6)
    assert notes.recv(0.05) == _notes(1)[0]  # the first sets the clock
    start, waited = time.monotonic(), runqueue_wait_s()
    assert notes.recv(0.05) is False  # due in 1e5 s: not yet, but back within the timeout
    assert notes.recv(None) is False  # no timeout: still back after at most MAX_WAIT_S
    # less the time this thread waited for a CPU (a loaded machine's); a sleep past either bound
    # (the timeout's 0.05 s, MAX_WAIT_S 0.25 s) by more than 0.2 s still fails
    assert time.monotonic() - start - (runqueue_wait_s() - waited) < 0.05 + 0.25 + 0.2


def test_tags_may_interleave_slightly_out_of_order_but_never_go_back(tmp_path: Path, paper_network) -> None:
    payload = bytes.fromhex("0101001bb80b000064")
    a, b = "C4:0B:3A:1D:00:01", "C4:0B:3A:1D:00:02"
    # live threads stamp before the shared queue orders them: b's 10.00 lands after a's 10.01
    notes = [Notification(10.01, 1.0, a, payload), Notification(10.00, 1.0, b, payload),
             Notification(10.11, 1.0, a, payload), Notification(10.05, 1.0, a, payload),  # a went back
             Notification(9.0, 1.0, b, payload),  # b far behind the latest record
             Notification(10.20, 1.0, b, payload)]
    path = tmp_path / "s.jsonl"
    with RecordingWriter(path, paper_network) as w:
        for note in notes:
            w.write(note)
    reader = RecordingReader(path, strict=False)
    assert [n.t_mono for n in reader] == [10.01, 10.00, 10.11, 10.20]
    assert reader.bad.counts == {"time went backwards": 2}
    assert reader.bad.first_line["time went backwards"] == 5
