"""CKNNA speed and memory: rsclviz's exact O(N k) implementation against the dense reference.

Prints, in one run (each case in its own process so peak memory is its own):
1. N = 4415 (the paper's analysis size), embeddings d = 2048 vs states d = 10, k = 10: the dense
   reference (Huh et al.'s algorithm, torch float32, N x N kernels and three N x N x N products)
   vs rsclviz, the speed ratio (target >= 10x) and the two values;
2. N = 100000, d = 256 vs states d = 10: rsclviz wall time and peak memory (target <= 2.5 GB),
   next to the floor: the time of the N x N x d similarity products of both kernels alone,
   computed blockwise (target: rsclviz within 1.3x of it), on two kinds of data:
   "latent" (linear embeddings of a shared 8-d latent, states from 3 of its dimensions) and
   "tanh" (issue 13: embeddings tanh(z W) + 0.5 noise of a 10-d Gaussian state z, states z;
   saturated, strongly clustered similarities).

Usage: python benchmarks/bench_cknna.py [--n-large 100000] [--skip-large] [--data latent,tanh]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np


def synthetic(n: int, d: int, s: int = 10, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Embeddings [n, d] and states [n, s] that share a low-dimensional latent (float32)."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, 8)).astype(np.float32)
    a = z @ rng.normal(size=(8, d)).astype(np.float32) + rng.normal(size=(n, d)).astype(np.float32)
    b = z[:, :3] @ rng.normal(size=(3, s)).astype(np.float32) + 0.3 * rng.normal(size=(n, s)).astype(np.float32)
    return a, b


def tanh_data(n: int, d: int, s: int = 10, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Embeddings tanh(z W) + 0.5 noise [n, d] and states z [n, s] (a Gaussian state; float32)."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, s)).astype(np.float32)
    w = rng.normal(size=(s, d)).astype(np.float32)
    a = np.tanh(z @ w) + 0.5 * rng.normal(size=(n, d)).astype(np.float32)
    return a.astype(np.float32), z


DATA = {"latent": synthetic, "tanh": tanh_data}


def dense_reference_torch(a: np.ndarray, b: np.ndarray, k: int) -> float:
    """Huh et al.'s CKNNA algorithm as they run it: dense torch float32 (written from the paper's
    definition; see tests/reference_impls.py for the float64 version used in the tests)."""
    import torch

    fa = torch.nn.functional.normalize(torch.from_numpy(a), dim=-1)
    fb = torch.nn.functional.normalize(torch.from_numpy(b), dim=-1)
    K, L = fa @ fa.T, fb @ fb.T
    n = K.shape[0]

    def hsic(Km, Lm):
        Kt, Lt = Km.clone().fill_diagonal_(0), Lm.clone().fill_diagonal_(0)
        v = (torch.sum(Kt * Lt.T) + Kt.sum() * Lt.sum() / ((n - 1) * (n - 2))
             - 2 * torch.sum(Kt @ Lt) / (n - 2))
        return v / (n * (n - 3))

    def sim(K1, L1):
        ik = torch.topk(K1.clone().fill_diagonal_(float("-inf")), k, dim=1).indices
        il = torch.topk(L1.clone().fill_diagonal_(float("-inf")), k, dim=1).indices
        m = torch.zeros(n, n).scatter_(1, ik, 1) * torch.zeros(n, n).scatter_(1, il, 1)
        return hsic(m * K1, m * L1)

    return (sim(K, L) / (torch.sqrt(sim(K, K) * sim(L, L)) + 1e-6)).item()


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2


def case(name: str, n: int, d: int, k: int, data: str = "latent") -> dict:
    """Run one measurement in this process; returns a JSON-able dict."""
    import torch  # imports stay outside the timed region

    from rsclviz.metrics.cknna import cknna

    a, b = DATA[data](n, d)
    base_rss = peak_rss_gb()
    t0 = time.perf_counter()
    if name == "dense":
        value = dense_reference_torch(a, b, k)
    elif name == "rsclviz":
        value = cknna(a, b, k).value
    elif name == "floor":
        value = float("nan")
        for x in (a, b):
            xt = torch.nn.functional.normalize(torch.from_numpy(x), dim=-1)
            for i in range(0, n, 2048):
                xt[i:i + 2048] @ xt.T  # the N x N x d products, nothing else
    else:
        raise ValueError(name)
    return {"case": name, "data": data, "n": n, "d": d, "k": k, "seconds": time.perf_counter() - t0,
            "value": value, "peak_rss_gb": peak_rss_gb(), "data_rss_gb": base_rss}


def run_isolated(name: str, n: int, d: int, k: int, data: str = "latent") -> dict:
    out = subprocess.run([sys.executable, __file__, "--case", name, "--n", str(n), "--d", str(d),
                          "--k", str(k), "--data", data], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--case")
    ap.add_argument("--n", type=int)
    ap.add_argument("--d", type=int)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--n-large", type=int, default=100_000)
    ap.add_argument("--skip-large", action="store_true")
    ap.add_argument("--data", default="latent,tanh", help="large-N data: latent, tanh (comma list)")
    args = ap.parse_args()
    if args.case:
        print(json.dumps(case(args.case, args.n, args.d, args.k, args.data)))
        return

    import torch

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    dense = run_isolated("dense", 4415, 2048, 10)
    ours = run_isolated("rsclviz", 4415, 2048, 10)
    print(f"N=4415 d=2048 vs s=10, k=10")
    print(f"  dense reference (torch float32): {dense['seconds']:7.2f} s  peak {dense['peak_rss_gb']:.2f} GB  value {dense['value']:.6f}")
    print(f"  rsclviz (exact, float64 values): {ours['seconds']:7.2f} s  peak {ours['peak_rss_gb']:.2f} GB  value {ours['value']:.6f}")
    print(f"  speed-up: {dense['seconds'] / ours['seconds']:.1f}x (target >= 10x); "
          f"|difference| {abs(dense['value'] - ours['value']):.2e} (float32 vs float64 kernels)")
    if args.skip_large:
        return
    n = args.n_large
    for data in args.data.split(","):
        if data not in DATA:
            raise SystemExit(f"--data: unknown {data!r}; choose from {', '.join(DATA)}")
        floor = run_isolated("floor", n, 256, 10, data)
        big = run_isolated("rsclviz", n, 256, 10, data)
        print(f"N={n} d=256 vs s=10, k=10, {data} data")
        print(f"  floor (N x N x d products of both kernels): {floor['seconds']:7.1f} s")
        print(f"  rsclviz: {big['seconds']:7.1f} s = {big['seconds'] / floor['seconds']:.2f}x the floor "
              f"(target <= 1.3x); peak {big['peak_rss_gb']:.2f} GB (target <= 2.5 GB; input data "
              f"{big['data_rss_gb']:.2f} GB of it); value {big['value']:.6f}")
    dense_gb = n * n * 4 / 1024 ** 3
    print(f"  (a dense N x N float32 matrix alone would take {dense_gb:.0f} GB)")


if __name__ == "__main__":
    main()
