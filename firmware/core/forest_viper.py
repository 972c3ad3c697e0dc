"""The compact forest's walk and permille in viper: machine-word loads, no allocation.

Native code: compiled with mpy-cross -march for the board (xtensawin on the ESP32-S3, x86
for the emulator's 32-bit build); core.forest falls back to its bytecode functions when
this module is missing or built for another architecture. Same algorithm and layout as
core.forest.walk and core.forest.permille (see there); the constants are repeated because
viper needs literals. Only MicroPython runs this: under CPython `ptr32` does not exist.
"""
import micropython


# heap-locked in tests/mp/forest_cases.py
@micropython.viper
def walk(nodes, leaves, roots, x, n_trees: int, xs) -> int:
    pn = ptr32(nodes)  # noqa: F821  (viper builtins)
    pl = ptr8(leaves)  # noqa: F821
    pt = ptr32(roots)  # noqa: F821
    px = ptr32(xs)  # noqa: F821
    nf = int(len(xs))
    k = 0
    while k < nf:  # once per frame: x may be any sequence, the walk reads words
        px[k] = int(x[k])
        k += 1
    acc = 0
    t = 0
    while t < n_trees:
        i = int(pt[t])
        end = int(pt[t + 1])
        lf = i + t
        while i < end:
            w = int(pn[i])
            k = (w >> 16) & 0xFF
            if int(px[w >> 25]) <= (w & 0xFFFF):
                if k == 0:
                    break
                i += 1
            else:
                lf += k + 1
                if w & 0x1000000:
                    break
                i += k + 1
        j = 3 * lf
        acc += int(pl[j]) | (int(pl[j + 1]) << 8) | (int(pl[j + 2]) << 16)
        t += 1
    return acc


# heap-locked in tests/mp/forest_cases.py
@micropython.viper
def permille(acc: int, n_trees: int) -> int:
    t = (acc & 0xFFFFF) * 1000  # < 2**30: fits the machine word
    v = 2 * (1000 * (acc >> 20) + (t >> 20)) + n_trees
    n2 = 2 * n_trees
    q = v // n2
    if v - q * n2 == n2 - 1 and (t & 0xFFFFF) >= 0x80000:
        q += 1
    return q
