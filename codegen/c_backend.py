"""The C backend: m2cgen's C for the forest, built with `gcc -std=c99 -Wall -Werror`.

`score(double *input, double *output)` fills the class probabilities in `classes_` order.
The host loads it through ctypes to check it against scikit-learn (same decisions,
probabilities within 1e-6: m2cgen averages with `* (1/n)` where sklearn divides by n),
and `bench_ns` times it natively with a small driver (no ctypes in the loop).
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
import tempfile
from pathlib import Path

import m2cgen
import numpy as np
from sklearn.ensemble import RandomForestClassifier

from codegen.errors import CodegenError
from codegen.export import _recursion_limit, forest_stats

CFLAGS = ("-std=c99", "-Wall", "-Werror", "-O2")

DRIVER = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

void score(double *input, double *output);

/* usage: driver ROWS_FILE N_FEATURES PASSES -> "ns_per_inference checksum" */
int main(int argc, char **argv) {
    if (argc != 4) return 2;
    int nf = atoi(argv[2]), passes = atoi(argv[3]);
    FILE *f = fopen(argv[1], "r");
    if (!f) return 3;
    size_t cap = 1024, n = 0;
    double *x = malloc(cap * nf * sizeof(double));
    double v;
    while (fscanf(f, "%lf%*[, \n]", &v) == 1) {
        if (n == cap * nf) { cap *= 2; x = realloc(x, cap * nf * sizeof(double)); }
        x[n++] = v;
    }
    fclose(f);
    size_t rows = n / nf;
    double out[2], sum = 0.0, best = -1.0;
    for (int p = 0; p < passes; p++) {
        struct timespec a, b;
        clock_gettime(CLOCK_MONOTONIC, &a);
        for (size_t r = 0; r < rows; r++) {
            score(x + r * nf, out);
            sum += out[1];
        }
        clock_gettime(CLOCK_MONOTONIC, &b);
        double ns = ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / rows;
        if (best < 0 || ns < best) best = ns;
    }
    printf("%.3f %.6f\n", best, sum);
    free(x);
    return 0;
}
"""


def generate_c(model: RandomForestClassifier) -> str:
    depth = forest_stats(model)["max_depth"]
    with _recursion_limit(1000 + 20 * (len(model.estimators_) + depth)):
        return m2cgen.export_to_c(model, function_name="score")


def _gcc() -> str:
    gcc = shutil.which("gcc")
    if gcc is None:
        raise CodegenError("gcc not found on PATH")
    return gcc


def _cc(args: list[str], what: str) -> None:
    res = subprocess.run([_gcc(), *CFLAGS, *args], capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise CodegenError(f"gcc failed on {what}:\n{(res.stderr + res.stdout).strip()[-3000:]}")


def compile_shared(src: Path, out: Path) -> Path:
    """`src` (m2cgen C) into a shared library `out` for ctypes."""
    out.parent.mkdir(parents=True, exist_ok=True)
    _cc(["-shared", "-fPIC", "-o", str(out), str(src)], str(src))
    return out


class CModel:
    """The compiled score() through ctypes."""

    def __init__(self, lib: Path, n_features: int, n_classes: int = 2):
        self._lib = ctypes.CDLL(str(lib))
        self._score = self._lib.score
        dp = ctypes.POINTER(ctypes.c_double)
        self._score.argtypes = [dp, dp]
        self._score.restype = None
        self.n_features = n_features
        self.n_classes = n_classes

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        X = np.ascontiguousarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise CodegenError(f"X must be (n, {self.n_features}), got {X.shape}")
        out = np.zeros((len(X), self.n_classes))
        dp = ctypes.POINTER(ctypes.c_double)
        for i in range(len(X)):
            self._score(X[i].ctypes.data_as(dp), out[i].ctypes.data_as(dp))
        return out


def build(model: RandomForestClassifier, out_dir: Path) -> tuple[Path, CModel]:
    """model.c and its shared library in out_dir; returns (model.c, loaded CModel)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    src = out_dir / "model.c"
    src.write_text(generate_c(model))
    lib = compile_shared(src, out_dir / "libmodel.so")
    return src, CModel(lib, int(model.n_features_in_), len(model.classes_))


def bench_ns(src: Path, X: np.ndarray, passes: int = 5) -> float:
    """Native nanoseconds per score() call over the rows of X, best of `passes`."""
    X = np.asarray(X)
    with tempfile.TemporaryDirectory(prefix="cbench-") as tmp:
        work = Path(tmp)
        (work / "driver.c").write_text(DRIVER)
        rows = work / "X.txt"
        rows.write_text("\n".join(",".join(map(str, r)) for r in X.tolist()) + "\n")
        exe = work / "bench"
        _cc(["-o", str(exe), str(work / "driver.c"), str(src)], "the C bench driver")
        res = subprocess.run([str(exe), str(rows), str(X.shape[1]), str(passes)],
                             capture_output=True, text=True, check=False, timeout=300)
        if res.returncode != 0:
            raise CodegenError(f"C bench failed ({res.returncode}): {res.stderr.strip()}")
        return float(res.stdout.split()[0])
