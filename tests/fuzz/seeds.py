"""Seed files for the package and forest targets: a small genuine package, made by the
real export (scikit-learn, the compact backend) and signed with a device key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sklearn.ensemble import RandomForestClassifier

from codegen.export import export_forest
from host import package as hpackage

KEY = bytes(range(32))


def make(root: Path) -> Path:
    """root/secret.bin and root/package/ (forest.bin, manifest.json, manifest.sig)."""
    rng = np.random.default_rng(0)
    X = rng.integers(0, 400, size=(300, 8))
    y = (X[:, 0] + X[:, 3] > 400).astype(int)
    model = RandomForestClassifier(n_estimators=3, max_depth=4, random_state=0).fit(X, y)
    built = export_forest(model, root / "built", model_id="fuzz-seed",
                          extra_manifest=hpackage.default_manifest_extra(), backend="compact",
                          train_data=(X, y))
    hpackage.signed_copy(built.dir, KEY, root / "package", counter=1)
    (root / "secret.bin").write_bytes(KEY)
    return root
