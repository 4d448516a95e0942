"""What an array argument costs a compiled call: the same body called with thirty 1-D
arrays and with one 2-D array holding them, ns per call (medians of 5).  Not a test.

    python bench/call_cost.py

The measurement behind ``solidray.kernel._lanes._setup_pairs``: numba passes each array to
a compiled (non-inlined) call as its fields, so a call's cost grows with the arrays it
takes, whatever the body does with them.
"""
from __future__ import annotations

import time

import numpy as np
from numba import njit

N = 30          # arrays
BRANCHES = 60   # a body too large for LLVM to inline
CALL = dict(nogil=True, error_model="numpy", _nrt=False)


def _bodies():
    many = "\n".join(
        f"    if x % {i + 7} == 3:\n"
        f"        a{i % N}[x % 3] += a{(i * 7 + 3) % N}[(x + {i}) % 3] * {i}.5\n"
        f"        for j in range(3):\n"
        f"            a{(i * 5 + 1) % N}[j] -= a{(i * 3 + 2) % N}[(j + x) % 3]"
        for i in range(BRANCHES))
    one = "\n".join(
        f"    if x % {i + 7} == 3:\n"
        f"        A[{i % N}, x % 3] += A[{(i * 7 + 3) % N}, (x + {i}) % 3] * {i}.5\n"
        f"        for j in range(3):\n"
        f"            A[{(i * 5 + 1) % N}, j] -= A[{(i * 3 + 2) % N}, (j + x) % 3]"
        for i in range(BRANCHES))
    return many, one


def build():
    many, one = _bodies()
    args = ", ".join(f"a{i}" for i in range(N))
    src = (f"def many(x, {args}):\n{many}\n    return x + 1\n\n"
           f"def loop_many(n, {args}):\n    s = 0\n    for i in range(n):\n"
           f"        s = many(s, {args})\n    return s\n\n"
           f"def one(x, A):\n{one}\n    return x + 1\n\n"
           f"def loop_one(n, A):\n    s = 0\n    for i in range(n):\n"
           f"        s = one(s, A)\n    return s\n")
    ns = {}
    exec(compile(src, "<call_cost>", "exec"), ns)
    g = {}
    for name in ("many", "one"):
        g[name] = njit(**CALL)(ns[name])
        ns[name] = g[name]   # (the loops' globals: they now call the compiled one)
    return njit(ns["loop_many"]), njit(ns["loop_one"])


def main():
    loop_many, loop_one = build()
    arrs = [np.zeros(3) for _ in range(N)]
    A = np.zeros((N, 3))
    loop_many(10, *arrs)
    loop_one(10, A)
    n = 1_000_000
    t_many, t_one = [], []
    for _ in range(5):
        t0 = time.perf_counter()
        loop_many(n, *arrs)
        t_many.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        loop_one(n, A)
        t_one.append(time.perf_counter() - t0)
    m, o = np.median(t_many) / n * 1e9, np.median(t_one) / n * 1e9
    print(f"{N} arrays: {m:.0f} ns per call; one array: {o:.0f} ns per call; "
          f"difference {m - o:.0f} ns ({(m - o) / (N - 1):.1f} ns per array)")


if __name__ == "__main__":
    main()
