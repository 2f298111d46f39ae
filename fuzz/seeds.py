#!/usr/bin/env python3
"""Seed corpus for the `rollout_admission` target: valid encoded RolloutChunks (signed and not)
for the small shapes of fuzz/src/lib.rs, so that the fuzzer starts from chunks that are admitted
and mutates them from there. No build needed: the protobuf encoding is written out by hand.

    python3 fuzz/seeds.py        # writes fuzz/corpus/rollout_admission/seed-*
"""
import hashlib
import hmac
import os
import struct

# Keep in step with fuzz/src/lib.rs.
T, D, MAX_SLOTS, H = 3, 3, 4, 4
KEY = b"crowdnav fuzz run key"


def varint(n):
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def key(field, wire):
    return varint(field << 3 | wire)


def uint(field, n):
    return key(field, 0) + varint(n) if n else b""


def ld(field, payload):
    return key(field, 2) + varint(len(payload)) + payload


def tensor(field, shape, value):
    n = 1
    for d in shape:
        n *= d
    body = ld(1, b"".join(varint(d) for d in shape)) + ld(2, struct.pack("<f", value) * n)
    return ld(field, body)


def chunk(actor, incarnation, sequence, version, b, s, bootstrap, episodes, signed):
    body = b"".join([
        ld(1, actor.encode()), uint(2, incarnation), uint(3, sequence), uint(4, version), uint(5, T), uint(6, b),
        tensor(7, [T, b, 9], 0.5), tensor(8, [T, b, s, D], 1.0), tensor(9, [T, b], float(s)),
        tensor(10, [T, b, 2], 0.1), tensor(11, [T, b], -1.0), tensor(12, [T, b], 0.0), tensor(13, [T, b], 1.0),
        tensor(14, [T + 1, b], 1.0), tensor(15, [T, b], 0.0), tensor(16, [b], 0.0), tensor(17, [b, H], 0.0),
    ])
    for i in range(episodes):
        body += ld(18, uint(1, i) + ld(2, b"success") + uint(3, 40) + key(4, 5) + struct.pack("<f", 1.5))
    tail = b""
    if bootstrap:
        tail = tensor(20, [b, 9], 0.5) + tensor(21, [b, s, D], 1.0) + tensor(22, [b], 1.0)
    mac = ld(19, hmac.new(KEY, body + tail, hashlib.sha256).digest()) if signed else b""
    return body + mac + tail


def main():
    out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "corpus", "rollout_admission")
    os.makedirs(out, exist_ok=True)
    n = 0
    for signed in (False, True):
        for version in (0, 2):
            for b, s, bootstrap, episodes in ((1, 1, False, 0), (2, MAX_SLOTS, True, 1), (4, 2, True, 2)):
                setup = bytes([int(signed) | version << 1])
                c = chunk("actor-a", 7, 1, max(0, version - (b == 4)), b, s, bootstrap, episodes, signed)
                with open(os.path.join(out, f"seed-{n:02}"), "wb") as f:
                    f.write(setup + c)
                n += 1
    print(f"wrote {n} seeds to {out}")


if __name__ == "__main__":
    main()
