"""Byte-level mutations of seed inputs, identical in shape on CPython and MicroPython.

Each interpreter draws from its own `random` generator, seeded by the caller: a failure
is replayed by running the same target with the same seed and count on the same
interpreter. Mutations are those that find parser bugs (AFL's havoc stage): bit flips,
interesting bytes and integers at random offsets, inserted, deleted or repeated runs,
truncation, and splices of two seeds.
"""
import random

INTERESTING8 = (0, 1, 0x7F, 0x80, 0xFF, 0x20, 0x22, 0x5C, 0x7B, 0x7D, 0x2D, 0x30, 0x39)
INTERESTING32 = (0, 1, 0x7FFF, 0x8000, 0xFFFF, 0x10000, 0x7FFFFFFF, 0x80000000,
                 0xFFFFFFFF, 1000000000)


def seed(n):
    random.seed(n)


def below(n):
    """An integer in [0, n), n at most 2**30."""
    return random.getrandbits(30) % n


def chance(per_1000):
    return random.getrandbits(10) % 1000 < per_1000


def pick(seq):
    return seq[below(len(seq))]


def noise(n):
    return bytes(random.getrandbits(8) for _ in range(n))


def _put32(b, i, v, width):
    for k in range(width):
        if i + k < len(b):
            b[i + k] = (v >> (8 * k)) & 0xFF


def mutate(data, corpus=None, max_len=512, max_ops=6):
    """data with 1 to max_ops random mutations; corpus (a list of bytes) for splices."""
    b = bytearray(data)
    for _ in range(1 + below(max_ops)):
        op = below(11)
        n = len(b)
        if op == 0 and n:
            b[below(n)] ^= 1 << below(8)
        elif op == 1 and n:
            b[below(n)] = random.getrandbits(8)
        elif op == 2 and n:
            b[below(n)] = pick(INTERESTING8)
        elif op == 3 and n:
            _put32(b, below(n), pick(INTERESTING32), 1 << below(3))
        elif op == 4:
            i = below(n + 1)
            b[i:i] = noise(1 + below(16))
        elif op == 5 and n:
            i = below(n)
            b[i:i + 1 + below(16)] = b""
        elif op == 6 and n:
            i = below(n)
            run = bytes(b[i:i + 1 + below(8)])
            b[i:i] = run * (1 + below(8))
        elif op == 7 and n:
            b[below(n):] = b""
        elif op == 8 and corpus:
            other = pick(corpus)
            i, j = below(n + 1), below(len(other) + 1)
            b = b[:i] + bytearray(other[j:])
        elif op == 9 and n > 1:
            i, j = below(n), below(n)
            b[i], b[j] = b[j], b[i]
        elif op == 10 and n:
            # an ASCII digit run: numbers in text formats grow past every bound
            i = below(n + 1)
            b[i:i] = b"9" * (1 + below(40))
        if len(b) > max_len:
            b[max_len:] = b""
    return bytes(b)
