"""Small BLE helpers shared by the Myo central and the host-link server."""


def le_bytes(text):
    """A 128-bit UUID string as it appears on air and in advertising (little-endian)."""
    h = text.replace("-", "")
    return bytes(int(h[30 - 2 * i:32 - 2 * i], 16) for i in range(16))


def advertises(adv, service):
    """True if advertising data lists the 128-bit service UUID (AD types 0x06/0x07)."""
    i = 0
    n = len(adv)
    while i + 1 < n:
        ln = adv[i]
        if ln == 0 or i + 1 + ln > n:
            return False
        t = adv[i + 1]
        if t == 0x06 or t == 0x07:
            j = i + 2
            while j + 16 <= i + 1 + ln:
                if bytes(adv[j:j + 16]) == service:
                    return True
                j += 16
        i += 1 + ln
    return False
