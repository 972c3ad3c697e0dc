"""The compact forest's tree walk in viper: machine-word loads, no allocation.

Native code: compiled with mpy-cross -march for the board (xtensawin on the ESP32-S3, the
host's architecture for the emulator); core.forest falls back to its bytecode walk when
this module is missing or built for another architecture. Same algorithm and layout as
core.forest.walk (see there); the constants are repeated because viper needs literals.
Only MicroPython runs this: under CPython `ptr32` does not exist.
"""
import micropython


@micropython.viper
def walk(nodes, right, roots, xb, n_trees: int) -> int:
    pn = ptr32(nodes)  # noqa: F821  (viper builtins)
    pr = ptr16(right)  # noqa: F821
    pt = ptr32(roots)  # noqa: F821
    px = ptr32(xb)  # noqa: F821
    acc = 0
    t = 0
    while t < n_trees:
        i = int(pt[t])
        w = int(pn[i])
        while (w >> 24) != 63:
            if int(px[w >> 24]) <= (w & 0xFFFFFF):
                i += 1
            else:
                i += int(pr[i])
            w = int(pn[i])
        acc += w & 0xFFFFFF
        t += 1
    return acc
