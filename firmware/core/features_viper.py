"""core.features.RawTD's per-sample work in viper: the 8 channels' rings and running sums.

Native code, like core.frames_viper (mpy-cross -march for the board); core.features falls
back to its bytecode loop when this module is missing. Same sums and frame as the
bytecode in core.features.RawTD.push (see there). Only MicroPython runs this.

The sample and the frame are core.features' and core.myo's array("l"): 4 bytes on the
32-bit board, 8 on a 64-bit build, where the low little-endian word is read (a sample,
|x| <= core.donning.SAMPLE_MAX) and the high word written as the sign. The state arrays
are array("i"), 4 bytes everywhere; a 32-bit word is sign-extended with (w ^ m) - m,
m = 1 << 31 (a no-op in 32-bit machine words).
"""
from array import array

import micropython
from micropython import const

_CH = const(8)  # core.features.CHANNELS, repeated: core.features imports this module
_MAX = const(65535)  # core.features.FEATURE_MAX
_L = len(bytes(array("l", [0]))) // 4  # 32-bit words per array("l") item: 1 or 2


# heap-locked in tests/mp/features_viper_cases.py (through core.features.RawTD.push)
@micropython.viper
def td(sample, base: int, t: int, prev, prev2, sums, ab, df, fl):
    """One raw sample into ring slot base..base+7: RawTD.push's channel loop."""
    ps = ptr32(sample)  # noqa: F821  (viper builtins)
    pp = ptr32(prev)  # noqa: F821
    pq = ptr32(prev2)  # noqa: F821
    pu = ptr32(sums)  # noqa: F821
    pa = ptr16(ab)  # noqa: F821
    pd = ptr16(df)  # noqa: F821
    pf = ptr8(fl)  # noqa: F821
    sl = int(_L)
    m = 1
    m = m << 31
    c = 0
    while c < _CH:
        x = int(ps[c * sl])
        x = (x ^ m) - m
        p1 = int(pp[c])
        p1 = (p1 ^ m) - m
        q = int(pq[c])
        q = (q ^ m) - m
        d = x - p1  # slope out of p1
        e = p1 - q  # slope into p1
        a = x
        if a < 0:
            a = 0 - a
        ad = d
        if ad < 0:
            ad = 0 - ad
        ae = e
        if ae < 0:
            ae = 0 - ae
        if a > _MAX:
            a = _MAX
        if ad > _MAX:
            ad = _MAX
        f = 0
        if ((x > 0 and p1 < 0) or (x < 0 and p1 > 0)) and ad >= t:
            f = 1
        if ((e > 0 and d < 0) or (e < 0 and d > 0)) and (ad >= t or ae >= t):
            f |= 2
        i = base + c
        old = int(pf[i])
        pu[c] = int(pu[c]) + a - int(pa[i])
        pu[_CH + c] = int(pu[_CH + c]) + ad - int(pd[i])
        pu[2 * _CH + c] = int(pu[2 * _CH + c]) + (f & 1) - (old & 1)
        pu[3 * _CH + c] = int(pu[3 * _CH + c]) + (f >> 1) - (old >> 1)
        pa[i] = a
        pd[i] = ad
        pf[i] = f
        pq[c] = p1
        pp[c] = x
        c += 1


# heap-locked in tests/mp/features_viper_cases.py (through core.features.RawTD.push)
@micropython.viper
def frame(sums, out):
    """out[k] = min(sums[k], FEATURE_MAX) for the 32 features: RawTD.push's frame copy."""
    pu = ptr32(sums)  # noqa: F821
    po = ptr32(out)  # noqa: F821
    sl = int(_L)
    m = 1
    m = m << 31
    k = 0
    while k < 4 * _CH:
        v = int(pu[k])
        v = (v ^ m) - m
        if v > _MAX:
            v = _MAX
        po[k * sl] = v
        if sl == 2:
            po[2 * k + 1] = -1 if v < 0 else 0
        k += 1
