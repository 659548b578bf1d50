"""Location Data decoding: decode_location_data against a bare struct.unpack_from loop.

Target: the decoder within 2x of the bare loop (it also validates and builds typed results).
"""

from __future__ import annotations

import struct

import numpy as np

from benchmarks.timing import best_of
from uwb2mav.ble.dwm1001 import Distance, LocationData, decode_location_data, encode_location_data

N = 20_000


def payloads() -> list[bytes]:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(N):
        k = int(rng.integers(2, 5))
        out.append(encode_location_data(LocationData.of(None, (
            Distance(int(a), float(rng.uniform(0.5, 20)), 100) for a in rng.integers(0, 0xFFFF, k)))))
    return out


def bare_loop(values: list[bytes]) -> None:
    head = struct.Struct("<BB")
    entry = struct.Struct("<HiB")
    for p in values:
        _kind, count = head.unpack_from(p, 0)
        off = 2
        for _ in range(count):
            entry.unpack_from(p, off)
            off += 7


def decoder_loop(values: list[bytes]) -> None:
    for p in values:
        decode_location_data(p)


def main() -> None:
    values = payloads()
    bare = best_of(lambda: bare_loop(values))
    ours = best_of(lambda: decoder_loop(values))
    print(f"bare struct.unpack_from loop : {N / bare:12,.0f} notifications/s")
    print(f"decode_location_data         : {N / ours:12,.0f} notifications/s")
    print(f"ratio decoder/bare time      : {ours / bare:.2f}x  (target <= 2x)")


if __name__ == "__main__":
    main()
