"""2-D / 3-D projections of embeddings (PCA, UMAP, t-SNE), seeded and cached on disk.

    from rsclviz.viz.projection import project
    xy = project(embeddings, method="pca", dim=2)          # float32 [N, 2], instant
    xyz = project(embeddings, method="umap", dim=3, seed=0) # cached after the first call

- `pca`: exact, deterministic (centred, float64: eigh of the d x d covariance when N >= d, SVD
  of the data otherwise; each axis' sign fixed so that its
  largest-magnitude loading is positive); `seed` is ignored. Input with fewer than `dim`
  informative directions is padded with zero columns.
- `umap`: umap-learn (`n_neighbors=15`, `min_dist=0.1`, euclidean, legacy 0.5.x layout
  pipeline set explicitly, `random_state=seed`, which makes it single-threaded and
  reproducible). numba's compiled code is cached in `NUMBA_CACHE_DIR` (set to
  `<cache dir>/numba` before umap is first imported, unless already set): ~2-4 min on a cold
  cache, ~20 s in a new process at N = 4415 with a warm one.
- `tsne`: openTSNE (`perplexity=30`, PCA initialisation, `random_state=seed`); in 2-D openTSNE
  picks the gradient method (Barnes-Hut below 10k samples, FFT above), in 3-D Barnes-Hut (its
  FFT method is 2-D only).

Keyword parameters (`n_neighbors`, `min_dist`, `perplexity`, ...) are passed to the method and
are part of the cache key. Results are cached under `cache_dir()`: `$RSCLVIZ_CACHE` if set,
else `~/.cache/rsclviz/projections`; one `.npy` per (input array, method, dim, seed,
parameters, library version), written atomically. An unreadable or mismatching cache entry is
recomputed and replaced.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np

from rsclviz.errors import RsclvizError
from rsclviz.io import atomic_path, read_npy
from rsclviz.validate import MAX_SEED, check_int

METHODS = ("pca", "umap", "tsne")
DIMS = (2, 3)
CACHE_ENV = "RSCLVIZ_CACHE"
# bump when an algorithm's defaults or post-processing change: old cache entries are then unused
_ALGO_VERSION = {"pca": 1, "umap": 1, "tsne": 1}
_DEFAULTS: dict[str, dict[str, Any]] = {
    "pca": {},
    "umap": {"n_neighbors": 15, "min_dist": 0.1, "metric": "euclidean"},
    "tsne": {"perplexity": 30.0, "metric": "euclidean", "n_iter": 500},
}


def cache_dir() -> Path:
    """Where projections are cached: `$RSCLVIZ_CACHE`, else ~/.cache/rsclviz/projections."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "rsclviz" / "projections"


def _library_version(method: str) -> str:
    if method == "umap":
        from importlib.metadata import version

        return version("umap-learn")
    if method == "tsne":
        from importlib.metadata import version

        return version("openTSNE")
    return ""


def cache_key(x: np.ndarray, method: str, dim: int, seed: int, params: dict[str, Any]) -> str:
    """sha256 (hex) of the float32 input (shape and bytes) and every parameter of the result."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    h = hashlib.sha256()
    h.update(json.dumps({
        "shape": list(x.shape), "method": method, "dim": dim,
        "seed": seed if method != "pca" else None, "params": params,
        "algo": _ALGO_VERSION[method], "library": _library_version(method),
    }, sort_keys=True, default=str).encode())
    h.update(memoryview(x).cast("B"))
    return h.hexdigest()


def cache_path(x: np.ndarray, method: str = "pca", dim: int = 2, seed: int = 0,
               cache_root: str | os.PathLike | None = None, **params: Any) -> Path:
    """The cache file `project(x, method, dim, seed, **params)` reads and writes."""
    check_int("seed", seed, 0, MAX_SEED)
    x = np.asarray(x)
    method, dim, full = _check(x, method, dim, params)
    return _path(cache_root, x, method, dim, seed, full)


def _path(cache_root: str | os.PathLike | None, x: np.ndarray, method: str, dim: int, seed: int,
          params: dict[str, Any]) -> Path:
    root = Path(cache_root) if cache_root is not None else cache_dir()
    return root / f"{method}-{dim}d-{cache_key(x, method, dim, seed, params)[:32]}.npy"


def _check(x: np.ndarray, method: str, dim: int, params: dict[str, Any]
           ) -> tuple[str, int, dict[str, Any]]:
    if method not in METHODS:
        raise RsclvizError(f"unknown projection {method!r}; expected one of {', '.join(METHODS)}")
    if dim not in DIMS:
        raise RsclvizError(f"projection dim must be 2 or 3, got {dim!r}")
    if x.ndim != 2:
        raise RsclvizError(f"projection input must be 2-D [N, d], got shape {x.shape}")
    unknown = sorted(set(params) - set(_DEFAULTS[method]))
    if unknown:
        raise RsclvizError(f"{method}: unknown parameter(s) {unknown}; "
                           f"allowed: {sorted(_DEFAULTS[method]) or 'none'}")
    return method, int(dim), {**_DEFAULTS[method], **params}


def project(x: np.ndarray, method: str = "pca", dim: int = 2, seed: int = 0, cache: bool = True,
            cache_root: str | os.PathLike | None = None, **params: Any) -> np.ndarray:
    """Project x [N, d] to float32 [N, dim] with PCA, UMAP or t-SNE (see module doc).

    `cache=False` neither reads nor writes the cache; `cache_root` overrides `cache_dir()`.
    Raises `RsclvizError` for an unknown method/dim/parameter, non-finite input, or too few
    samples for the method.
    """
    check_int("seed", seed, 0, MAX_SEED)
    x = np.asarray(x)
    method, dim, full = _check(x, method, dim, params)
    x = np.ascontiguousarray(x, dtype=np.float32)
    if not np.isfinite(x).all():
        raise RsclvizError("projection input holds NaN/inf values")
    n = x.shape[0]
    if n == 0:
        raise RsclvizError("projection input has no samples")
    if method != "pca" and n < 5:
        raise RsclvizError(f"{method} needs at least 5 samples, got {n} (use pca)")
    path = _path(cache_root, x, method, dim, seed, full)
    if cache:
        hit = _read_cache(path, n, dim)
        if hit is not None:
            return hit
    if method == "pca":
        y = _pca(x, dim)
    elif method == "umap":
        y = _umap(x, dim, seed, full, path.parent)
    else:
        y = _tsne(x, dim, seed, full)
    y = np.ascontiguousarray(y, dtype=np.float32)
    if cache:
        _save(path, y)
    return y


def _read_cache(path: Path, n: int, dim: int) -> np.ndarray | None:
    """The cached array if it is a readable float32 [n, dim] of finite values, else None."""
    y = _load(path)
    if y is None or y.dtype != np.float32 or y.shape != (n, dim) or not np.isfinite(y).all():
        return None
    return y


def _load(path: Path) -> np.ndarray | None:
    if not path.is_file():
        return None
    try:  # sizes bounded before reading: a damaged cache file is a miss, never a MemoryError
        return read_npy(path)
    except RsclvizError:
        return None


def _save(path: Path, y: np.ndarray) -> None:
    try:
        with atomic_path(path, suffix=".npy") as tmp:
            np.save(tmp, y, allow_pickle=False)
    except OSError:  # an unwritable cache is not an error: the result is still returned
        pass


def cached_array(name: str, inputs: list[np.ndarray], params: dict[str, Any],
                 compute: Callable[[], np.ndarray], check: Callable[[np.ndarray], bool],
                 cache: bool = True, cache_root: str | os.PathLike | None = None) -> np.ndarray:
    """`compute()` cached under the cache dir, keyed by the input arrays and `params` (used for
    derived per-sample arrays such as task-phase labels). `check(cached)` validates an entry;
    a failing or unreadable one is recomputed and replaced."""
    h = hashlib.sha256(json.dumps({"name": name, "params": params}, sort_keys=True,
                                  default=str).encode())
    for a in inputs:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(memoryview(a).cast("B") if a.dtype.kind != "U" else a.tobytes())
    root = Path(cache_root) if cache_root is not None else cache_dir()
    path = root / f"{name}-{h.hexdigest()[:32]}.npy"
    if cache:
        hit = _load(path)
        if hit is not None and check(hit):
            return hit
    y = compute()
    if cache:
        _save(path, y)
    return y


def _pca(x: np.ndarray, dim: int) -> np.ndarray:
    # Hand-written on purpose: scikit-learn's same computation (PCA svd_solver="covariance_eigh",
    # components signed by their largest loading) needs scikit-learn >= 1.5, and Isaac-GR00T pins
    # 1.4.2, whose only exact solver is a full SVD: 8.4 s vs 2.8 s here at 4415 x 2048 (float64,
    # one thread), with signs taken from U instead. Values agree with 1.5's to 2e-13.
    xc = x.astype(np.float64) - x.astype(np.float64).mean(axis=0)
    n, d = xc.shape
    k = min(dim, n, d)
    if d <= n:  # eigen-decomposition of the d x d covariance: cheap for N >> d
        w, v = np.linalg.eigh(xc.T @ xc)
        comps = v[:, np.argsort(w)[::-1][:k]].T
    else:
        _, _, vt = np.linalg.svd(xc, full_matrices=False)
        comps = vt[:k]
    big = np.argmax(np.abs(comps), axis=1)
    comps = comps * np.sign(comps[np.arange(k), big])[:, None]
    y = xc @ comps.T
    if k < dim:
        y = np.concatenate([y, np.zeros((n, dim - k))], axis=1)
    return y


def use_numba_cache(root: Path | None = None) -> None:
    """Point numba's compiled-code cache at `<root>/numba` (root: `cache_dir()`) unless
    NUMBA_CACHE_DIR is already set; numba reads it at import, so this re-reads numba's config
    when numba is already imported."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    os.environ["NUMBA_CACHE_DIR"] = str((cache_dir() if root is None else root) / "numba")
    if "numba" in sys.modules:
        try:
            from numba.core import config

            config.reload_config()
        except Exception:  # pragma: no cover - a numba without reload_config
            pass


def _umap(x: np.ndarray, dim: int, seed: int, params: dict[str, Any], root: Path) -> np.ndarray:
    use_numba_cache(root)
    import warnings

    with warnings.catch_warnings():  # "Tensorflow not installed; ParametricUMAP unavailable"
        warnings.simplefilter("ignore", ImportWarning)
        import umap  # after NUMBA_CACHE_DIR: numba reads it when umap's functions are compiled

    n = x.shape[0]
    kw = dict(n_components=dim, n_neighbors=min(int(params["n_neighbors"]), n - 1),
              min_dist=float(params["min_dist"]), metric=params["metric"], random_state=seed,
              n_jobs=1, init="spectral" if n > dim + 1 else "random")
    try:  # umap-learn >= 0.6: keep the 0.5.x nearest-neighbour settings and layout
        reducer = umap.UMAP(compatibility_layout=True, **kw)
    except TypeError:  # umap-learn 0.5.x: no such argument (it always lays out that way)
        reducer = umap.UMAP(**kw)
    return reducer.fit_transform(x)


def _tsne(x: np.ndarray, dim: int, seed: int, params: dict[str, Any]) -> np.ndarray:
    from openTSNE import TSNE

    n = x.shape[0]
    perplexity = min(float(params["perplexity"]), max((n - 1) / 3.0, 1.0))
    tsne = TSNE(n_components=dim, perplexity=perplexity, metric=params["metric"],
                n_iter=int(params["n_iter"]),
                # PCA cannot give `dim` columns from fewer input dimensions (1-D embeddings)
                initialization="pca" if x.shape[1] >= dim else "spectral", random_state=seed,
                negative_gradient_method="auto" if dim <= 2 else "bh", n_jobs=1, verbose=False)
    return np.asarray(tsne.fit(x))
