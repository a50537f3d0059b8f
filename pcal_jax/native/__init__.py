"""Native XLA:CPU kernels, compiled on first use: the grid kNN search (``grid_knn.cc``).

The search that the Chamfer/normal losses run 11 times per step of ``ours`` is, written in
XLA ops, mostly XLA:CPU's single-threaded ``TopK`` (``docs/decisions.md``). ``grid_knn.cc``
does the same exact search query by query as an XLA FFI custom call, ≈ 7× faster on this
project's CPU. It is built the first time a CPU program traces it — ``$CXX`` (else ``c++``
or ``g++``) against the FFI headers that jaxlib ships (``jax.ffi.include_dir()``) — into
``$PCAL_NATIVE_CACHE`` (default ``~/.cache/pcal_jax/native``), keyed by a hash of the
source, the flags and the jaxlib version, so a rebuild happens only when one of them changes.

Nothing depends on it: without a compiler, when the build fails, with
``PCAL_JAX_NATIVE=0``, inside ``disabled()``, or on a GPU/TPU, ``knn.knn`` runs its
XLA search (the same neighbours, ties aside; tested). A failed build is reported once as a
warning with the compiler's message.

This sub-package sits under ``knn.py`` (its only user) and holds process state — whether the library was built and
registered, and the ``disabled()`` switch — the way JAX's own caches do; traced programs stay
pure functions of their inputs.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path
from typing import Iterator, Optional, Tuple

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

__all__ = ["available", "enabled", "disabled", "grid_knn", "build", "MAX_K"]

_SOURCE = Path(__file__).with_name("grid_knn.cc")
# Largest k the kernel keeps per query (kMaxK in grid_knn.cc); larger k use the XLA search.
MAX_K = 64
_TARGET = "pcal_grid_knn"
# -ffp-contract=off: no fused multiply-adds, so distances round as XLA's do (same ties).
_FLAGS = ("-O3", "-fno-trapping-math", "-std=c++17", "-shared", "-fPIC", "-ffp-contract=off")

_lock = threading.Lock()
_state: dict = {}  # "ok": bool once a build was attempted; "error": its message
_disabled_depth = 0


def _cache_dir() -> Path:
    env = os.environ.get("PCAL_NATIVE_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pcal_jax" / "native"


def _compiler() -> Optional[str]:
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and (path := shutil.which(name)):
            return path
    return None


def build() -> Path:
    """Compile ``grid_knn.cc`` (if not cached) and return the shared library's path.

    Raises ``RuntimeError`` with the compiler's output when there is no compiler or the
    build fails. The library is written to a temporary file and renamed into place, so
    concurrent processes never load a half-written one.
    """
    cxx = _compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found (set $CXX, or install g++/clang++)")
    include = jax.ffi.include_dir()
    digest = hashlib.sha256()
    for part in (_SOURCE.read_bytes(), " ".join(_FLAGS).encode(), jaxlib.__version__.encode(), cxx.encode()):
        digest.update(part)
    folder = _cache_dir()
    path = folder / f"libpcal_native_{digest.hexdigest()[:16]}.so"
    if path.exists():
        return path
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".so.tmp")
    os.close(fd)
    try:
        cmd = [cxx, *_FLAGS, f"-I{include}", str(_SOURCE), "-o", tmp]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"building {_SOURCE.name} failed ({' '.join(cmd)}):\n{done.stderr.strip()}")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def available() -> bool:
    """Whether the native kernels are built and registered with XLA (builds them on first call)."""
    with _lock:
        if "ok" not in _state:
            try:
                library = ctypes.cdll.LoadLibrary(str(build()))
                jax.ffi.register_ffi_target(_TARGET, jax.ffi.pycapsule(library.PcalGridKnn), platform="cpu")
                _state["ok"] = True
            except Exception as err:  # no compiler, a failed build, an FFI mismatch: fall back
                _state["ok"], _state["error"] = False, str(err)
                warnings.warn(f"pcal_jax.native: using the XLA kNN search instead of the native one: {err}",
                              RuntimeWarning, stacklevel=2)
        return _state["ok"]


def enabled() -> bool:
    """Whether traced code should call the native kernels now (on CPU; see the module doc)."""
    if _disabled_depth or os.environ.get("PCAL_JAX_NATIVE", "1") == "0":
        return False
    return available()


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Trace the XLA versions inside this block (for comparisons).

    It acts on tracing only: a function that ``jax.jit`` traced before keeps its program (jit
    caches traces per function), so jit a new function inside the block.
    """
    global _disabled_depth
    _disabled_depth += 1
    try:
        yield
    finally:
        _disabled_depth -= 1


def grid_knn(query, ref, ref_valid, k: int, grid: Tuple[int, int], tile: Tuple[int, int],
             margin: float) -> Tuple[jax.Array, jax.Array]:
    """The native search of ``knn._select_neighbours_grid``: ``(idx (Q, k) int32, found (Q, k))``.

    ``query`` (Q, 3), ``ref`` (H·W, 3) row major, ``ref_valid`` (H·W,) bool; ``tile`` the
    tile shape, dividing ``grid``. vmap adds leading batch dimensions (every operand is
    broadcast to them). CPU only: call it under ``jax.lax.platform_dependent``.
    """
    out = (jax.ShapeDtypeStruct(query.shape[:-1] + (k,), jnp.int32),
           jax.ShapeDtypeStruct(query.shape[:-1] + (k,), jnp.bool_))
    call = jax.ffi.ffi_call(_TARGET, out, vmap_method="broadcast_all")
    return call(query.astype(jnp.float32), ref.astype(jnp.float32), ref_valid.astype(jnp.bool_),
                k=np.int64(k), height=np.int64(grid[0]), width=np.int64(grid[1]), tile_h=np.int64(tile[0]),
                tile_w=np.int64(tile[1]), margin=np.float32(margin))
