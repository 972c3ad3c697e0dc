"""Per-profile budgets of a model package: flash bytes and the RAM the model holds.

RAM is measured, not estimated: the model is loaded exactly as the firmware loads it
(m2cgen's model.mpy imported; forest.bin through core.forest) in the device's MicroPython
(v1.28.0, 32-bit, firmware frozen in: codegen/unixport.py) at the profile's heap
(`codegen.measure`), and what stays allocated after a collection is its cost. It must fit
the profile's `model_ram` (firmware/core/profiles.py: what the heap leaves beside the
application) and the flashed files its `flash`. On the 64-bit fallback the RAM figures
are an upper bound (pointers and GC blocks twice the size); flash figures are exact.

    python -m codegen.budget PACKAGE_DIR     # that package against every profile
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from codegen import unixport
from codegen.errors import CodegenError
from codegen.measure import Loader, measure_ram
from host.firmware import use_firmware

use_firmware()
from core import profiles  # noqa: E402

KiB = 1024


def ram_note() -> str:
    """What the RAM figures mean, for the interpreter that measured them."""
    if unixport.select().bits == 32:
        return (f"RAM measured in MicroPython v{unixport.VERSION}, 32-bit, firmware frozen in, "
                "as on the ESP32")
    return ("RAM measured in the MicroPython unix port (64-bit): an upper bound for the "
            "32-bit ESP32")


def profile(name: str) -> dict[str, Any]:
    try:
        p = profiles.PROFILES[name]
    except KeyError:
        raise CodegenError(f"unknown board profile {name!r}; choose one of "
                           f"{', '.join(sorted(profiles.PROFILES))}") from None
    return p


def heapsize(name: str) -> str:
    return f"{profile(name)['heap'] // KiB}K"


@dataclass
class Budget:
    backend: str
    profile: str
    heap: int
    ram_budget: int
    flash_budget: int
    flash_bytes: int | None = None
    ram_bytes: int | None = None  # held once loaded; None when it did not load
    alloc_per_call: int | None = None  # one score() call (a list of floats, any backend)
    alloc_per_frame: int | None = None  # one frame's classifier (core.intent): 0 for compact
    fast: bool | None = None  # compact: the viper walk was in use
    error: str | None = None
    skipped: str | None = None  # why it was not even built or measured
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def fits(self) -> bool:
        return (self.skipped is None and self.error is None and self.ram_bytes is not None
                and self.flash_bytes is not None and self.ram_bytes <= self.ram_budget
                and self.flash_bytes <= self.flash_budget)

    def why_not(self) -> str:
        """One line naming the numbers."""
        head = f"{self.backend} on {self.profile}"
        if self.skipped:
            return f"{head}: {self.skipped}"
        if self.error or self.ram_bytes is None:
            return (f"{head}: does not load in the {self.heap // KiB} KiB heap "
                    f"({self.error}); flash {self.flash_bytes} B")
        parts = []
        if self.ram_bytes > self.ram_budget:
            parts.append(f"holds {self.ram_bytes} B of RAM, over the {self.ram_budget} B "
                         f"model budget of the {self.heap // KiB} KiB heap")
        if self.flash_bytes is not None and self.flash_bytes > self.flash_budget:
            parts.append(f"needs {self.flash_bytes} B of flash, over the "
                         f"{self.flash_budget} B package budget")
        if not parts:
            return f"{head}: fits ({self.summary()})"
        return f"{head}: " + "; ".join(parts)

    def summary(self) -> str:
        ram = "-" if self.ram_bytes is None else f"{self.ram_bytes}"
        return (f"RAM {ram}/{self.ram_budget} B, flash {self.flash_bytes}/"
                f"{self.flash_budget} B")

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["fits"] = self.fits
        d["ram_note"] = ram_note()
        return d


def new(backend: str, profile_name: str) -> Budget:
    p = profile(profile_name)
    if "model_ram" not in p:
        raise CodegenError(f"profile {profile_name!r} has no model_ram budget")
    return Budget(backend=backend, profile=profile_name, heap=p["heap"],
                  ram_budget=p["model_ram"], flash_budget=p["flash"])


def measure(backend: str, profile_name: str, loader: Loader, flashed: list[str],
            row: list[int] | None = None, n_features: int = 8) -> Budget:
    """Load the model as the device would, at the profile's heap; flash = `flashed` files."""
    b = new(backend, profile_name)
    b.flash_bytes = loader.flash_bytes(flashed)
    r = measure_ram(loader, heapsize(profile_name), row=row, n_features=n_features)
    if r["fits"]:
        b.ram_bytes = r["ram_bytes"]
        b.alloc_per_call = r.get("alloc_per_call")
        b.alloc_per_frame = r.get("alloc_per_frame")
        b.fast = r.get("fast")
    else:
        b.error = r["error"]
    return b


def skipped(backend: str, profile_name: str, why: str, flash_bytes: int | None = None) -> Budget:
    b = new(backend, profile_name)
    b.skipped = why
    b.flash_bytes = flash_bytes
    return b


def refuse(budgets: list[Budget]) -> CodegenError:
    lines = "\n  ".join(b.why_not() for b in budgets)
    return CodegenError(f"the model does not fit the {budgets[0].profile} profile:\n  {lines}\n"
                        f"({ram_note()}; train fewer or shallower trees)")


def package_report(package: Path) -> list[Budget]:
    """A package's model measured against every profile (the export checks only its own)."""
    import json

    from codegen.measure import compact_loader, m2cgen_loader

    package = Path(package)
    manifest = json.loads((package / "manifest.json").read_text())
    backend = manifest["backend"]
    entry = {"m2cgen": "model.mpy", "compact": "forest.bin"}[backend]
    loader = (m2cgen_loader(package / entry) if backend == "m2cgen"
              else compact_loader(package / entry))
    return [measure(backend, name, loader, [entry], n_features=manifest["n_features"])
            for name in sorted(profiles.PROFILES)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="a model package against every board profile")
    ap.add_argument("package", type=Path)
    args = ap.parse_args(argv)
    for b in package_report(args.package):
        print(b.why_not())
    print(f"({ram_note()})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
