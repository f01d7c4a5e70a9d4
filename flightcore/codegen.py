"""Native code for CasADi functions: generate C once per machine, compile, cache, load.

The plant's physics (``plant.dynamics.multirotor``) and its emulated autopilot's 100 Hz laws (attitude cascade,
mixer, position loop), and the companion's NMPC prediction model (``companion.control.nmpc_model``), are written
once as CasADi SX expressions. Evaluated by CasADi's virtual machine they already
beat small-array numpy; compiled with the system C compiler they cost about a microsecond per call. A library
is keyed by everything its C code depends on (the source files that build the expression, this file, the CasADi
version, the compiler flags and the function's shape), stored in a user cache directory and loaded with
``casadi.external``. Without a compiler, or when that fails, the same Function runs in the VM: slower, same
numbers (``-ffp-contract=off`` keeps the C arithmetic the VM's). ``MPCFLIGHT_NO_CODEGEN=1`` forces the VM,
``MPCFLIGHT_CACHE_DIR`` moves the cache.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import casadi as ca
import numpy as np

log = logging.getLogger(__name__)

# -O3 halves the physics step against -O1; -ffp-contract=off (no fused multiply-add) and no -ffast-math keep the
# arithmetic IEEE, so the C code computes bit for bit what the VM computes (tests/plant/test_plant_codegen.py).
DEFAULT_CFLAGS = ("-O3", "-ffp-contract=off")


def cache_dir() -> Path:
    env = os.environ.get("MPCFLIGHT_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mpcflight"


def c_compiler() -> str | None:
    """The C compiler the generated code is built with: ``$CC`` (default gcc), else cc; None if neither."""
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


def code_key(sources: Sequence[str | Path], extra: str = "", cflags: Sequence[str] = DEFAULT_CFLAGS) -> str:
    """Cache key: the sources that build the expression, this file, CasADi, the flags, ``extra`` (the shape)."""
    digest = hashlib.sha256()
    for path in (*sources, __file__):
        digest.update(Path(path).read_bytes())
    digest.update(f"{ca.__version__}|{' '.join(cflags)}|{extra}".encode())
    return digest.hexdigest()[:16]


def _compile(
    stem: str, functions: Callable[[], Sequence[ca.Function]], so_path: Callable[[bytes], Path], cflags: Sequence[str]
) -> Path | None:
    """Generate C for ``functions()`` into one library, compile it unless ``so_path(source)`` exists; None if
    impossible (``MPCFLIGHT_NO_CODEGEN``, no compiler, a failed build: callers then keep the VM)."""
    if os.environ.get("MPCFLIGHT_NO_CODEGEN"):
        return None
    compiler = c_compiler()
    if compiler is None:
        return None
    try:
        with tempfile.TemporaryDirectory() as tmp:
            c_name = f"{stem}.c"
            cg = ca.CodeGenerator(c_name, {"with_header": False})
            for fun in functions():
                cg.add(fun)
            cg.generate(tmp + os.sep)
            target = so_path((Path(tmp) / c_name).read_bytes())
            if target.exists():
                return target
            tmp_so = Path(tmp) / "out.so"
            cmd = [compiler, *cflags, "-fPIC", "-shared", "-o", str(tmp_so), c_name, "-lm"]
            subprocess.run(cmd, cwd=tmp, check=True, capture_output=True, timeout=300)
            target.parent.mkdir(parents=True, exist_ok=True)
            part = target.parent / f".{target.name}.{os.getpid()}"
            shutil.copyfile(tmp_so, part)
            os.replace(part, target)  # atomic: a concurrent process never loads a half-written file
            return target
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        log.warning("code generation for %s failed, using the CasADi virtual machine: %s", stem, exc)
        return None


def compiled_library(
    name: str, build: Callable[[], ca.Function], key: str, cflags: Sequence[str] = DEFAULT_CFLAGS
) -> Path | None:
    """Path of the compiled ``build()`` (a Function called ``name``), made on first use; None if impossible.

    Keyed by ``key`` (``code_key``: the sources), so a cached library is found without building the expression.
    """
    so_path = cache_dir() / f"{name}_{key}.so"
    if so_path.exists() and not os.environ.get("MPCFLIGHT_NO_CODEGEN"):
        return so_path

    def functions() -> list[ca.Function]:
        fun = build()
        if fun.name() != name:
            raise RuntimeError(f"built function is called {fun.name()!r}, expected {name!r}")
        return [fun]

    return _compile(name, functions, lambda _source: so_path, cflags)


def compile_functions(
    functions: Sequence[ca.Function], stem: str, cflags: Sequence[str] = DEFAULT_CFLAGS
) -> dict[str, ca.Function] | None:
    """The functions as native code in one library keyed by a hash of its generated C, or None (use the VM).

    For functions built from run-time values (a vehicle model, a step, a horizon): the generated source itself
    is the key, so changed numbers never reuse stale code.
    """

    def so_path(source: bytes) -> Path:
        digest = hashlib.sha256(source)
        digest.update(f"{ca.__version__}|{' '.join(cflags)}".encode())
        return cache_dir() / f"{stem}_{digest.hexdigest()[:16]}.so"

    library = _compile(stem, lambda: functions, so_path, cflags)
    if library is None:
        return None
    try:
        return {fn.name(): ca.external(fn.name(), str(library)) for fn in functions}
    except RuntimeError as exc:
        log.warning("cannot load %s, using the CasADi virtual machine: %s", library, exc)
        return None


_FUNCTIONS: dict[tuple[str, str, bool], ca.Function] = {}


def load_function(
    name: str,
    build: Callable[[], ca.Function],
    sources: Sequence[str | Path],
    extra: str = "",
    compiled: bool = True,
    cflags: Sequence[str] = DEFAULT_CFLAGS,
) -> ca.Function:
    """The (per-process cached) Function ``name``: native code when possible, else ``build()`` in the VM.

    ``name`` must be unique per shape (e.g. carry the rotor count); ``extra`` names that shape in the key.
    """
    key = code_key(sources, extra, cflags)
    cache_key = (name, key, compiled)
    if cache_key not in _FUNCTIONS:
        fun = None
        library = compiled_library(name, build, key, cflags) if compiled else None
        if library is not None:
            try:
                fun = ca.external(name, str(library))
            except RuntimeError as exc:
                log.warning("cannot load %s, using the CasADi virtual machine: %s", library, exc)
        _FUNCTIONS[cache_key] = fun if fun is not None else build()
    return _FUNCTIONS[cache_key]


def is_compiled(fun: ca.Function) -> bool:
    return fun.class_name() != "SXFunction"


class Bound:
    """A Function bound to fixed float arrays: ``eval()`` reads ``args`` and writes ``res`` in place.

    No allocation and no conversion per call (``Function.buffer()`` over memoryviews), which is what makes a
    native call from Python cost about a microsecond. Arrays passed in are used as they are (they must be
    contiguous float64 of the input's / output's size); missing ones are allocated as zeros.
    """

    __slots__ = ("args", "buffer", "eval", "res")

    def __init__(
        self,
        fun: ca.Function,
        args: Sequence[np.ndarray | None] | None = None,
        res: Sequence[np.ndarray | None] | None = None,
    ) -> None:
        given_args = list(args or [])
        given_res = list(res or [])
        self.args = [_array(fun.nnz_in(i), given_args[i] if i < len(given_args) else None, f"{fun.name()} input {i}")
                     for i in range(fun.n_in())]
        self.res = [_array(fun.nnz_out(i), given_res[i] if i < len(given_res) else None, f"{fun.name()} output {i}")
                    for i in range(fun.n_out())]
        self.buffer, self.eval = fun.buffer()  # the buffer must outlive its evaluator: both kept here
        for i, arr in enumerate(self.args):
            self.buffer.set_arg(i, memoryview(arr))
        for i, arr in enumerate(self.res):
            self.buffer.set_res(i, memoryview(arr))


def _array(size: int, arr: np.ndarray | None, what: str) -> np.ndarray:
    if arr is None:
        return np.zeros(size)
    if arr.dtype != np.float64 or arr.size != size or not arr.flags.c_contiguous:
        raise ValueError(f"{what}: need a contiguous float64 array of {size}, got {arr.dtype} {arr.shape}")
    return arr
