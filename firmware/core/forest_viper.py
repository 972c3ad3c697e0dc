"""The compact forest's walk in viper: machine-word loads, no allocation.

Native code: compiled with mpy-cross -march for the board (xtensawin on the ESP32-S3, x86
for the emulator's 32-bit build); core.forest falls back to its bytecode functions when
this module is missing or built for another architecture. Same algorithm and layout as
core.forest.walk and core.forest.permille (see there); the constants, and the layout of
Forest.words, are repeated because viper needs literals. Only MicroPython runs this:
under CPython `ptr32` does not exist.
"""
import micropython


def walker(words, leaves, mode):
    """The forest's classifier as a viper function of the features alone, made once at
    load (it allocates its closure): mode 0 gives the trees' summed vote acc, mode 1
    P(class 1) and mode 2 P(class 0) in permille, round(1000 * acc / D) half up. The
    arrays are closed over, so a frame costs one call from bytecode straight into native
    code: an argument list and a bytecode wrapper cost more than 30 trees' walk."""

    # heap-locked in tests/mp/forest_cases.py and tests/mp/alloc_cases.py
    @micropython.viper
    def run(x) -> int:
        # Nodes and features are reached by byte address, a load at offset 0: viper
        # scales a variable index with four adds (its x86 and Xtensa emitters alike).
        w = ptr32(words)  # noqa: F821  (viper builtins)
        pl = ptr8(leaves)  # noqa: F821
        xa = uint(w) + 4 * uint(w[2])  # noqa: F821  words[W_XS]: the features' int32 copy
        px = ptr32(xa)  # noqa: F821
        nf = int(w[3])  # words[W_FEATURES]
        k = 0
        while k < nf:  # once per frame: x may be any sequence, the walk reads words
            px[k] = int(x[k])
            k += 1
        pt = ptr32(uint(w) + 16)  # noqa: F821  roots at ROOTS_AT (4)
        na = uint(w) + 4 * uint(w[1])  # noqa: F821  words[W_NODES]
        n_trees = int(w[0])  # words[W_TREES]
        acc = 0
        t = 0
        while t < n_trees:
            i = int(pt[t])
            lf = i + t
            t += 1
            if i < int(pt[t]):  # else a tree with no split: its one leaf
                a = na + 4 * uint(i)  # noqa: F821
                while True:  # checked at load: every path ends on a leaf of this tree
                    v = int(ptr32(a)[0])  # noqa: F821
                    # feature (bits 25..29) as a byte offset: (v >> 25) * 4
                    if int(ptr32(xa + uint((v >> 23) & 0x7C))[0]) <= (v & 0xFFFF):  # noqa: F821
                        if not v & 0xFF0000:  # K = 0: the left child is a leaf
                            break
                        a += 4
                    else:  # skip this node and the K of its left subtree, and K + 1 leaves
                        k = ((v >> 16) & 0xFF) + 1
                        lf += k
                        if v & 0x1000000:
                            break
                        a += uint(4 * k)  # noqa: F821
            j = 3 * lf
            acc += int(pl[j]) | (int(pl[j + 1]) << 8) | (int(pl[j + 2]) << 16)
        m = int(mode)
        if m == 0:
            return acc
        # core.forest.permille: acc = ah * SCALE + al, every product below 2**30
        r = (acc & 0xFFFFF) * 1000
        v = 2 * (1000 * (acc >> 20) + (r >> 20)) + n_trees
        n2 = 2 * n_trees
        q = v // n2
        if v - q * n2 == n2 - 1 and (r & 0xFFFFF) >= 0x80000:
            q += 1
        if m == 2:
            return 1000 - q
        return q

    return run
