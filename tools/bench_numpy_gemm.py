#!/usr/bin/env python3
"""numpy (OpenBLAS) reference figures for the GEMM shapes of `ecovla bench kernels`.

Times `Y = X @ W.T` with f32 X[M×K] and W[N×K] (the nn.Linear layout ecovla reads), for
the same dense shapes and thread count as the Rust benchmark, and prints the result in the
same JSON shape as `ecovla bench kernels --json`:

    {"threads": 2, "library": "openblas 0.3.x (Haswell)", "cases": [{"op": "gemm", ...}]}

The BLAS threads are pinned with threadpoolctl to `--threads` (default: every CPU, what
`ecovla` uses by default), and the BLAS that runs (threadpoolctl info: library, version,
kernel architecture, threading layer) is printed on stderr and recorded in the JSON.
Without threadpoolctl the threads come from OPENBLAS_NUM_THREADS (which
`ecovla bench kernels --compare numpy` sets for this script) and the library is named as
unknown.

This machine may set OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE in the environment, which can
pin OpenBLAS to a slower kernel or a wrong cache size. For a fair comparison unset both for
this command only:

    env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE python3 tools/bench_numpy_gemm.py --json numpy.json
"""

import argparse
import json
import os
import statistics
import sys
import time

import contextlib

import numpy as np

try:
    from threadpoolctl import threadpool_info, threadpool_limits
except ImportError:  # the threads then come from OPENBLAS_NUM_THREADS
    threadpool_info = None
    threadpool_limits = None

M = 605
# (K, N) of a Llama-2-7B block and of a smaller block (hidden 1024, intermediate 2816).
SHAPES = [(4096, 4096), (4096, 11008), (11008, 4096), (1024, 1024), (1024, 2816), (2816, 1024)]
QUICK_SHAPES = [(64, 96), (96, 64)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--json", help="also write the JSON to this file")
    ap.add_argument("--quick", action="store_true", help="small shapes only")
    ap.add_argument("--only", metavar="K,N", help="just this shape (e.g. 4096,11008)")
    ap.add_argument("--m", type=int, default=M, help="rows of X (tokens), default 605")
    args = ap.parse_args()

    limits = (
        threadpool_limits(limits=args.threads, user_api="blas")
        if threadpool_limits
        else contextlib.nullcontext()
    )
    with limits:
        info = threadpool_info() if threadpool_info else []
        blas = [i for i in info if i.get("user_api") == "blas"]
        for i in blas:
            print(
                f"BLAS: {i.get('internal_api')} {i.get('version')} "
                f"kernel={i.get('architecture')} threads={i.get('num_threads')} "
                f"threading={i.get('threading_layer')} ({i.get('filepath')})",
                file=sys.stderr,
            )
        for var in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "OPENBLAS_NUM_THREADS"):
            if var in os.environ:
                print(f"note: {var}={os.environ[var]} is set", file=sys.stderr)
        library = ", ".join(
            f"{i.get('internal_api')} {i.get('version')} ({i.get('architecture')})" for i in blas
        ) or ("unknown" if threadpool_info else "unknown (threadpoolctl is not installed)")

        rng = np.random.default_rng(0)
        cases = []
        shapes = QUICK_SHAPES if args.quick else SHAPES
        if args.only:
            shapes = [tuple(int(v) for v in args.only.split(","))]
        for k, n in shapes:
            m = args.m
            x = rng.standard_normal((m, k), dtype=np.float32)
            w = rng.standard_normal((n, k), dtype=np.float32)
            y = np.empty((m, n), dtype=np.float32)
            np.matmul(x, w.T, out=y)  # warm-up
            times = []
            for _ in range(args.runs):
                t0 = time.perf_counter()
                np.matmul(x, w.T, out=y)
                times.append(time.perf_counter() - t0)
            med = statistics.median(times)
            gflops = 2.0 * m * k * n / med / 1e9
            cases.append({
                "op": "gemm", "m": m, "k": k, "n": n, "weight_dtype": "f32",
                "sparsity": "none", "ratio": 0.0, "median_s": med, "min_s": min(times),
                "gflops": gflops, "runs": args.runs,
            })
            print(f"gemm m={m} k={k} n={n} f32: {med * 1e3:.2f} ms  {gflops:.1f} GFLOPS",
                  file=sys.stderr)

    out = {"threads": args.threads, "library": library, "blas_info": blas, "cases": cases}
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
