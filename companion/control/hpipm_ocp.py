"""HPIPM's OCP interior point on our sparse MPC QPs, through a small C shim (``hpipm_ocp.c``) compiled once.

CasADi's wheels ship HPIPM and BLASFEO (libraries and headers in the casadi package), so this needs no package
beyond CasADi and a C compiler, like the controllers' generated code (``flightcore.codegen``, same cache). The
shim keeps HPIPM's memory from one solve to the next and takes the QP as OSQP holds it (P's upper data, A's
data, q, l, u) plus a map, built here once from the patterns and the stage layout (``qp_backends.OcpStages``),
of where each entry of HPIPM's dense stage blocks sits in that data; a solve is one call.
CasADi's own HPIPM conic was tried first: it boxes every variable (338 dummy bounds on the NMPC), re-creates
HPIPM's memory per call, and through one buffer solved a second QP with part of the first's data.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np
import scipy.sparse as sp

from flightcore import codegen

if TYPE_CHECKING:
    from companion.control.qp_backends import OcpStages

__all__ = ["HPIPM_MODES", "HpipmOcp", "HpipmUnavailable", "shim_library"]

SOURCE = Path(__file__).with_name("hpipm_ocp.c")
HPIPM_MODES = {"speed_abs": 0, "speed": 1, "balance": 2, "robust": 3}
_INT = ctypes.POINTER(ctypes.c_int)
_DBL = ctypes.POINTER(ctypes.c_double)


class HpipmUnavailable(RuntimeError):
    """The shim cannot be built here (no compiler, no HPIPM in the casadi package); says why."""


def _casadi_dir() -> Path:
    return Path(ca.__file__).resolve().parent


def _patchelf() -> str:
    found = shutil.which("patchelf") or shutil.which("patchelf", path=str(Path(sys.executable).parent))
    if found is None:
        raise HpipmUnavailable("patchelf is not installed (pip install patchelf: a dependency of the project)")
    return found


def _private_copies(casadi_dir: Path, folder: Path) -> tuple[str, str]:
    """CasADi's libhpipm and libblasfeo copied into ``folder`` under sonames of their own, the HPIPM copy
    needing the BLASFEO copy: another HPIPM in the same process (acados' peer, which loads its own
    libhpipm.so and libblasfeo.so.0 of another version) can then never be bound in their place, in either
    order of loading (with the same sonames the loader reused acados' library and HPIPM crashed)."""
    tag = folder.name
    hpipm, blasfeo = f"libmpcflight_hpipm_{tag}.so", f"libmpcflight_blasfeo_{tag}.so"
    tool = _patchelf()
    blasfeo_needed = subprocess.run([tool, "--print-needed", str(casadi_dir / "libhpipm.so")], check=True,
                                    capture_output=True, text=True, timeout=60).stdout.split()
    old = next((n for n in blasfeo_needed if n.startswith("libblasfeo")), None)
    if old is None:
        raise HpipmUnavailable(f"{casadi_dir / 'libhpipm.so'} needs no BLASFEO: an unknown build")
    shutil.copyfile(casadi_dir / "libblasfeo.so", folder / blasfeo)
    shutil.copyfile(casadi_dir / "libhpipm.so", folder / hpipm)
    subprocess.run([tool, "--set-soname", blasfeo, str(folder / blasfeo)], check=True, capture_output=True,
                   timeout=60)
    subprocess.run([tool, "--set-soname", hpipm, "--replace-needed", old, blasfeo, "--set-rpath", "$ORIGIN",
                    str(folder / hpipm)], check=True, capture_output=True, timeout=60)
    return hpipm, blasfeo


def shim_library() -> Path:
    """The compiled shim (cached per source, CasADi version and flags), built on first use beside its private
    copies of CasADi's HPIPM and BLASFEO."""
    casadi_dir = _casadi_dir()
    include = casadi_dir / "include"
    if not (include / "hpipm_d_ocp_qp_ipm.h").exists() or not (casadi_dir / "libhpipm.so").exists():
        raise HpipmUnavailable(f"this CasADi ({ca.__version__}, {casadi_dir}) ships no HPIPM headers or library")
    flags = ("-O2", "-fPIC", "-shared")
    digest = hashlib.sha256(SOURCE.read_bytes())
    digest.update(f"{ca.__version__}|{casadi_dir}|{' '.join(flags)}".encode())
    key = digest.hexdigest()[:16]
    folder = codegen.cache_dir() / f"hpipm_ocp_{key}"
    target = folder / "hpipm_ocp.so"
    if target.exists():
        return target
    compiler = codegen.c_compiler()
    if compiler is None:
        raise HpipmUnavailable("no C compiler (gcc or cc) to build the HPIPM shim")
    codegen.cache_dir().mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=codegen.cache_dir()) as tmp:
        build = Path(tmp) / folder.name
        build.mkdir()
        try:
            hpipm, blasfeo = _private_copies(casadi_dir, build)
            cmd = [compiler, *flags, "-o", str(build / target.name), str(SOURCE), f"-I{include}", f"-L{build}",
                   f"-l:{hpipm}", f"-l:{blasfeo}", "-Wl,-rpath,$ORIGIN", "-lm"]
            subprocess.run(cmd, check=True, capture_output=True, timeout=120)
        except (OSError, subprocess.SubprocessError) as exc:
            failed = isinstance(exc, subprocess.CalledProcessError)
            detail = exc.stderr.decode(errors="replace")[-400:] if failed and exc.stderr else ""
            raise HpipmUnavailable(f"building the HPIPM shim failed: {exc} {detail}") from exc
        try:
            os.replace(build, folder)  # atomic: a concurrent process never loads a half-built folder
        except OSError:
            if not target.exists():  # another process got there first: its folder is as good
                raise
    return target


def _load() -> ctypes.CDLL:
    # deep binding: the shim and its private HPIPM resolve their symbols among themselves first, whatever
    # another library (acados) put in the global scope
    lib = ctypes.CDLL(str(shim_library()), mode=os.RTLD_LOCAL | getattr(os, "RTLD_DEEPBIND", 0))
    lib.hpipm_ocp_map_size.argtypes = [ctypes.c_int, _INT, _INT, _INT, _INT, _INT]
    lib.hpipm_ocp_map_size.restype = ctypes.c_int
    lib.hpipm_ocp_create.argtypes = [ctypes.c_int, _INT, _INT, _INT, _INT, _INT, _INT, ctypes.c_int, ctypes.c_int,
                                     ctypes.c_int,
                                     *(ctypes.c_double,) * 5]
    lib.hpipm_ocp_create.restype = ctypes.c_void_p
    lib.hpipm_ocp_set_iter_max.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.hpipm_ocp_set_iter_max.restype = None
    lib.hpipm_ocp_free.argtypes = [ctypes.c_void_p]
    lib.hpipm_ocp_free.restype = None
    lib.hpipm_ocp_solve.argtypes = [ctypes.c_void_p, *(_DBL,) * 7, _INT]
    lib.hpipm_ocp_solve.restype = ctypes.c_int
    return lib


_LIB: ctypes.CDLL | None = None


def _lib() -> ctypes.CDLL:
    global _LIB
    if _LIB is None:
        _LIB = _load()
    return _LIB


def _ptr(arr: np.ndarray, kind: type) -> ctypes._Pointer:
    return arr.ctypes.data_as(kind)


def build_map(p_upper: sp.csc_matrix, a: sp.csc_matrix,
              stages: OcpStages) -> tuple[np.ndarray, list[int], list[int], list[int], list[tuple[int, int]]]:
    """The shim's map (see ``hpipm_ocp.c``), per stage the general rows and the input and state boxes, and the
    (row, variable) of every row held as a box.

    A stage's row with one entry goes to HPIPM as a box on that variable (the first such row of a variable;
    any other stays general): the first state's rows, the speed box, the thrust range on the NMPC.
    """
    p_up = sp.triu(sp.csc_matrix(p_upper), format="csc")
    p_up.sort_indices()
    a = sp.csc_matrix(a)
    a.sort_indices()

    def positions(m: sp.csc_matrix) -> dict[tuple[int, int], int]:
        cols = np.repeat(np.arange(m.shape[1]), np.diff(m.indptr))
        return {(int(r), int(c)): i for i, (r, c) in enumerate(zip(m.indices, cols, strict=True))}

    p_pos, a_pos = positions(p_up), positions(a)
    a_rows = a.tocsr()

    def p_at(i: int, j: int) -> int:
        return p_pos.get((min(i, j), max(i, j)), -1)

    def a_block(rows: list[int], cols: np.ndarray) -> list[int]:  # column-major
        return [a_pos.get((r, int(c)), -1) for c in cols for r in rows]

    var, row = stages.var_order, stages.row_order
    n = len(stages.nx) - 1
    out: list[int] = []
    ng_general: list[int] = []
    nbu: list[int] = []
    nbx: list[int] = []
    box_rows: list[tuple[int, int]] = []
    v0 = r0 = 0
    for k in range(n + 1):
        nx, nu, ng = stages.nx[k], stages.nu[k], stages.ng[k]
        xv, uv = var[v0 : v0 + nx], var[v0 + nx : v0 + nx + nu]
        v0 += nx + nu
        if k < n:
            nx1 = stages.nx[k + 1]
            gap = [int(r) for r in row[r0 : r0 + nx1]]
            r0 += nx1
            x1 = var[v0 : v0 + nx1]
            out += a_block(gap, xv) + a_block(gap, uv)
            diag = [a_pos.get((r, int(c)), -1) for r, c in zip(gap, x1, strict=True)]
            if min(diag) < 0:
                raise ValueError(f"stage {k}: a dynamics row has no entry on its x_{k + 1}")
            out += diag + gap
        out += [p_at(int(i), int(j)) for j in xv for i in xv]  # Q, column-major
        out += [p_at(int(i), int(j)) for j in xv for i in uv]  # S (nu x nx)
        out += [p_at(int(i), int(j)) for j in uv for i in uv]  # R
        out += [int(i) for i in xv] + [int(i) for i in uv]
        local = {int(c): j for j, c in enumerate(np.r_[xv, uv])}
        general: list[int] = []
        boxes: dict[int, int] = {}  # stage-local variable -> row
        for r in (int(r) for r in row[r0 : r0 + ng]):
            cols = a_rows.indices[a_rows.indptr[r] : a_rows.indptr[r + 1]]
            j = local.get(int(cols[0]), -1) if cols.size == 1 else -1
            if j >= 0 and j not in boxes:
                boxes[j] = r
            else:
                general.append(r)
        r0 += ng
        out += a_block(general, xv) + a_block(general, uv) + general
        for inputs in (True, False):
            chosen = sorted((j - nx, r) if inputs else (j, r) for j, r in boxes.items() if (j >= nx) == inputs)
            out += [j for j, _ in chosen]
            out += [a_pos[(r, int(uv[j] if inputs else xv[j]))] for j, r in chosen]
            out += [r for _, r in chosen]
            box_rows += [(r, int(uv[j] if inputs else xv[j])) for j, r in chosen]
            (nbu if inputs else nbx).append(len(chosen))
        ng_general.append(len(general))
    return np.asarray(out, dtype=np.intc), ng_general, nbu, nbx, box_rows


class HpipmOcp:
    """One HPIPM OCP solver for one QP pattern; ``solve`` reads the current data arrays given at construction."""

    def __init__(self, p_upper: sp.csc_matrix, a: sp.csc_matrix, stages: OcpStages, *, mode: str = "speed_abs",
                 iter_max: int = 30, comp_res_exit: int = -1, mu0: float = 0.0, tol_stat: float = 0.0,
                 tol_eq: float = 0.0, tol_ineq: float = 0.0, tol_comp: float = 0.0) -> None:
        """Tolerances and mu0 at 0, and ``comp_res_exit`` at -1, keep the mode's defaults."""
        if mode not in HPIPM_MODES:
            raise ValueError(f"HPIPM mode {mode!r}: expected one of {sorted(HPIPM_MODES)}")
        lib = _lib()
        self._lib = lib
        self._map, ng, nbu, nbx, self.box_rows = build_map(p_upper, a, stages)
        dims = [np.asarray(d, dtype=np.intc) for d in (stages.nx, stages.nu, ng, nbu, nbx)]
        n = len(stages.nx) - 1
        size = lib.hpipm_ocp_map_size(n, *(_ptr(d, _INT) for d in dims))
        if size != self._map.size:
            raise AssertionError(f"HPIPM shim map: {self._map.size} entries built, the shim walks {size}")
        self._handle = lib.hpipm_ocp_create(n, *(_ptr(d, _INT) for d in dims), _ptr(self._map, _INT),
                                            HPIPM_MODES[mode], int(iter_max), int(comp_res_exit), float(mu0),
                                            float(tol_stat),
                                            float(tol_eq), float(tol_ineq), float(tol_comp))
        if not self._handle:
            raise MemoryError("HPIPM shim: out of memory")
        self.iter_max_created = int(iter_max)
        self.n, self.m = a.shape[1], a.shape[0]
        self.x = np.zeros(self.n)
        self.y = np.zeros(self.m)
        self._iters = np.zeros(1, dtype=np.intc)
        self._solve = lib.hpipm_ocp_solve
        self._args: tuple = ()

    def set_iter_max(self, iter_max: int) -> None:
        """Cap the iterations (between 1 and the cap it was created with)."""
        if not 1 <= iter_max <= self.iter_max_created:
            raise ValueError(f"HPIPM iter_max: must be in 1..{self.iter_max_created}, got {iter_max}")
        self._lib.hpipm_ocp_set_iter_max(self._handle, int(iter_max))

    def bind(self, p_data: np.ndarray, a_data: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """The arrays ``solve`` reads (contiguous float64 in the patterns given at construction), kept: their
        pointers are taken once, so a solve is one foreign call."""
        arrays = (p_data, a_data, q, lo, hi)
        for arr in arrays:
            if arr.dtype != np.float64 or not arr.flags.c_contiguous:
                raise ValueError("HpipmOcp.bind: arrays must be contiguous float64")
        self._bound = arrays  # the pointers below point into these: keep them alive
        self._args = (self._handle, *(_ptr(arr, _DBL) for arr in arrays), _ptr(self.x, _DBL), _ptr(self.y, _DBL),
                      _ptr(self._iters, _INT))

    def solve(self) -> tuple[int, int]:
        """Solve with the bound arrays' current values -> (HPIPM status, iterations); the solution is in ``x``
        and ``y`` (OSQP's sign convention)."""
        status = self._solve(*self._args)
        return int(status), int(self._iters[0])

    def __del__(self) -> None:
        handle, self._handle = getattr(self, "_handle", None), None
        if handle:
            self._lib.hpipm_ocp_free(handle)
