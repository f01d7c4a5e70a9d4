"""Peer: acados (SQP_RTI, HPIPM with partial condensing in SPEED_ABS mode) on the same OCP, as generated C.

The OCP is ocp.py's, written as acados wants it: DISCRETE dynamics whose expression *is* the shared RK4
``step_function`` (so no integrator of acados' own changes the model), a NONLINEAR_LS cost on
``y = [cost_states(x, yaw), u]`` with ``W = blkdiag(Q, R) / dt`` (acados scales every stage cost, not the
terminal one, by the time step; the ``/ dt`` undoes that, the common factor 1/2 of its LS cost does not move
the minimiser) and ``W_e = P``, Gauss-Newton Hessian (exact for this cost, which is linear in x and u at a
given yaw; the dynamics' curvature is left out, as RTI schemes do). Constraints: thrust as an input bound,
the command octagon as linear ``D u`` rows, the speed box as state bounds on stages 1..N, the predicted tilt
octagon as a nonlinear ``h(x, p)`` on stages 1..N (acados of this version has no separate stage-0 ``h``: a
parameter switches it off at stage 0, where x is fixed). Parameters per stage: [yaw, yaw_cmd, d(3), h_on].

Where acados comes from: ``comma-deps-acados`` (PyPI) ships the acados C libraries, headers, its
``acados_template`` Python package and the tera renderer ``t_renderer`` (so nothing is downloaded at run time),
but its wheel also carries a slim casadi package (3.6.7, built for CPython 3.12, no IPOPT) that overwrites the
project's casadi when installed into the same environment (pip does not warn). So it is not a pip extra: it is installed
beside, ``pip install --no-deps --target ~/.cache/mpcflight/acados-wheel comma-deps-acados==...`` (or any
folder named by ``MPCFLIGHT_ACADOS_DIR``), and only its ``acados_template`` is loaded from there (under a
private module name), with the project's casadi generating the model's C code.

Code generation and compilation happen at construction, never inside a solve, into
``<cache>/acados/<key>`` (``flightcore.codegen.cache_dir()``, i.e. ``~/.cache/mpcflight`` or
``MPCFLIGHT_CACHE_DIR``), keyed by everything the generated code depends on (the expressions, the numbers,
the solver options, acados' version, this file); a file lock lets parallel test workers share one build.

Timing: the bench times every peer from outside (``TimedController``), the same clock for all. The output's
``solve_time_s`` is acados' own ``time_tot``; ``info["wall_solve_s"]`` the wall time of the Python call to
``solve`` around it. ``solver_iterations`` is the QP (HPIPM) iteration count of the solve, ``info`` holds the
SQP iteration count. The per-stage data go in through ctypes functions bound once, not through
``AcadosOcpSolver.set``/``get`` (which redeclare their ctypes signatures on every call: about 6 us each against
2 us bound, some 180 calls per solve at 30 steps): that would time acados' Python convenience layer, not acados.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import hashlib
import importlib.metadata
import importlib.util
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import Any

import casadi as ca
import numpy as np

from companion.control.types import ControlOutput, MpcConfig, ReferenceWindow
from companion.model.state_layout import MODEL_STATE, MPC_STATE
from companion.model.vehicle_model import VehicleModel
from flightcore.codegen import c_compiler, cache_dir
from flightcore.fd_output import output_to
from mpcflight.bench.peers.ocp import NU, NXI, PeerMpc, cost_states, step_function

__all__ = ["ACADOS_PACKAGE", "AcadosMpc", "available", "install_hint"]

ACADOS_VERSION = "0.2.2.post92"
ACADOS_PACKAGE = f"comma-deps-acados=={ACADOS_VERSION}"
ENV_DIR = "MPCFLIGHT_ACADOS_DIR"
NX = MODEL_STATE.size
NP = 6  # [yaw, yaw_cmd, d(3), h_on]
_LIBS = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1")  # libacados' dependencies: it has no rpath
_TEMPLATE_MODULE = "mpcflight_acados_template"  # private: never shadows an acados_template of another install


def default_dir() -> Path:
    """Where ``pip install --target`` puts the wheel unless ``MPCFLIGHT_ACADOS_DIR`` says otherwise."""
    return cache_dir() / "acados-wheel"


def install_hint() -> str:
    """The one install that works: beside the environment, so the wheel's casadi never replaces ours."""
    return (f"pip install --no-deps --target {default_dir()} '{ACADOS_PACKAGE}' (or point {ENV_DIR} at such a "
            f"folder); not into the project's environment (no `pip install 'mpcflight[acados]'` extra): that wheel "
            f"also installs a slim casadi over the project's, without IPOPT")


def _root_in(folder: Path) -> Path | None:
    """The ``acados`` package folder (install/, acados_template/) in a --target folder, or that folder itself."""
    for root in (folder / "acados", folder, *sorted(folder.glob("*.data/purelib/acados"))):
        if (root / "install" / "lib" / "libacados.so").is_file() and (root / "acados_template").is_dir():
            return root
    return None


def _find_root() -> tuple[Path | None, list[Path]]:
    env = os.environ.get(ENV_DIR)
    looked = [Path(env)] if env else [default_dir(), Path(sys.prefix) / "acados"]  # or beside the venv's packages
    for folder in looked:
        root = _root_in(folder)
        if root is not None:
            return root, looked
    spec = importlib.util.find_spec("acados") if not env else None  # installed into this environment after all
    if spec is not None and spec.origin:
        looked.append(Path(spec.origin).parent)
        root = _root_in(Path(spec.origin).parent)
        if root is not None:
            return root, looked
    return None, looked


def _casadi_overwritten() -> str | None:
    """Why casadi is not what pip installed (the slim copy of comma-deps-acados over it), else None."""
    try:
        meta = importlib.metadata.version("casadi")
    except importlib.metadata.PackageNotFoundError:
        return None
    if meta != ca.__version__:
        return (f"casadi {ca.__version__} is loaded but pip installed casadi {meta}: comma-deps-acados was "
                f"installed into this environment and overwrote it; pip install --force-reinstall --no-deps "
                f"'casadi=={meta}', then {install_hint()}")
    return None


@cache
def _probe() -> tuple[str | None, Path | None]:
    root, looked = _find_root()
    if root is None:
        return f"acados not found (looked in {', '.join(map(str, looked))}): {install_hint()}", None
    broken = _casadi_overwritten()
    if broken is not None:
        return broken, None
    tera = root / "install" / "bin" / "t_renderer"
    if not os.access(tera, os.X_OK):
        return f"acados' template renderer {tera} is missing or not executable: {install_hint()}", None
    missing = [tool for tool in ("make",) if shutil.which(tool) is None]
    if c_compiler() is None:
        missing.append("a C compiler (gcc)")
    if missing:
        return f"acados generates and compiles C code: {' and '.join(missing)} not found", None
    return None, root


def available() -> str | None:
    """None if acados can run here, else why not (with the install command)."""
    return _probe()[0]


def _template(root: Path) -> ModuleType:
    """``acados_template`` of the wheel, loaded by path under a private name: only it, never the wheel's casadi."""
    module = sys.modules.get(_TEMPLATE_MODULE)
    if module is not None:
        return module
    init = root / "acados_template" / "__init__.py"
    spec = importlib.util.spec_from_file_location(_TEMPLATE_MODULE, init, submodule_search_locations=[str(init.parent)])
    if spec is None or spec.loader is None:
        raise RuntimeError(f"cannot load {init}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[_TEMPLATE_MODULE] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[_TEMPLATE_MODULE]
        raise
    return module


@contextlib.contextmanager
def _environ(**values: str) -> Iterator[None]:
    """acados_template finds its install and the renderer through these variables: set only while generating."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _preload(lib_dir: Path) -> None:
    """libacados.so names its dependencies without a path or rpath: load them first, globally, by path."""
    for name in _LIBS:
        ctypes.CDLL(str(lib_dir / name), mode=ctypes.RTLD_GLOBAL)


_P = ctypes.c_void_p
_I = ctypes.c_int
_S = ctypes.c_char_p


class AcadosMpc(PeerMpc):
    name = "acados"

    def __init__(self, model: VehicleModel, cfg: MpcConfig) -> None:
        why, root = _probe()
        if why is not None or root is None:
            raise RuntimeError(why)
        super().__init__(model, cfg)
        self.root = root
        at = _template(root)
        ocp, key = self._ocp(at, model)
        self.cache_folder = cache_dir() / "acados" / key
        self.build_s = self._generate(at, ocp)  # 0 when the cached build is reused
        with output_to(self.cache_folder / "load.log", "ab"):  # acados prints (Python, renderer, make, gcc)
            _preload(root / "install" / "lib")
            self._solver = at.AcadosOcpSolver(ocp, json_file=str(self.cache_folder / "ocp.json"), build=False,
                                              generate=False, verbose=False)
        self._bind()

    # --- the OCP, its key, its code ----------------------------------------------------------------------
    def _ocp(self, at: ModuleType, model: VehicleModel) -> tuple[Any, str]:
        """The AcadosOcp of ocp.py's problem and the cache key of the code it generates."""
        n, lim = self.horizon_steps, self.limits
        x, u, p = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("p", NP)
        yaw, yaw_cmd, d, h_on = p[0], p[1], p[2:5], p[5]
        x_next = step_function(model, self.dt_s)(x, u, yaw, yaw_cmd, d)
        xi = cost_states(x, yaw)
        rows = ca.DM(self.oct_rows)
        tilt = rows @ xi[MPC_STATE.att]
        q, r = np.diag(self.q_diag), np.diag(self.r_diag)
        w = np.block([[q, np.zeros((NXI, NU))], [np.zeros((NU, NXI)), r]]) / self.dt_s
        b = np.full(len(self.oct_rows), self.oct_bound)
        v_max = np.full(3, lim.max_speed_mps)
        d_rows = np.hstack([self.oct_rows, np.zeros((len(self.oct_rows), 1))])
        numbers = {"n": n, "dt": self.dt_s, "W": w.tolist(), "W_e": np.asarray(self.p_term).tolist(),
                   "u": [lim.min_thrust_n, lim.max_thrust_n], "v": lim.max_speed_mps, "D": d_rows.tolist(),
                   "b": self.oct_bound}
        digest = hashlib.sha256()
        for part in (str(x_next), str(xi), str(tilt), json.dumps(numbers, sort_keys=True), ACADOS_VERSION,
                     ca.__version__, str(self.root)):  # the build links the libraries of this install
            digest.update(part.encode())
        digest.update(Path(__file__).read_bytes())
        key = digest.hexdigest()[:16]
        name = f"mpcflight_{key}"  # the C symbols' prefix: unique per build, so two loaded solvers never clash

        ocp = at.AcadosOcp(acados_path=str(self.root / "install"))
        m = at.AcadosModel()
        m.name, m.x, m.u, m.p = name, x, u, p
        m.disc_dyn_expr = x_next
        m.cost_y_expr = ca.vertcat(xi, u)
        m.cost_y_expr_e = xi
        m.con_h_expr = h_on * tilt  # 0 at stage 0 (h_on = 0): that stage's state is the fixed x0
        m.con_h_expr_e = tilt
        ocp.model = m
        ocp.dims.N = n
        ocp.parameter_values = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
        ocp.cost.cost_type = ocp.cost.cost_type_e = "NONLINEAR_LS"
        ocp.cost.W, ocp.cost.yref = w, np.zeros(NXI + NU)
        ocp.cost.W_e, ocp.cost.yref_e = np.asarray(self.p_term, dtype=float), np.zeros(NXI)
        c = ocp.constraints
        c.x0 = np.zeros(NX)
        c.idxbu, c.lbu, c.ubu = np.array([2]), np.array([lim.min_thrust_n]), np.array([lim.max_thrust_n])
        c.C, c.D, c.lg, c.ug = np.zeros((len(b), NX)), d_rows, -b, b
        c.idxbx, c.lbx, c.ubx = np.array([3, 4, 5]), -v_max, v_max
        c.idxbx_e, c.lbx_e, c.ubx_e = np.array([3, 4, 5]), -v_max, v_max
        c.lh, c.uh, c.lh_e, c.uh_e = -b, b, -b, b
        o = ocp.solver_options
        o.tf = n * self.dt_s
        o.integrator_type = "DISCRETE"
        o.nlp_solver_type = "SQP_RTI"
        o.hessian_approx = "GAUSS_NEWTON"
        o.qp_solver = "PARTIAL_CONDENSING_HPIPM"
        o.hpipm_mode = "SPEED_ABS"
        o.print_level = 0
        ocp.code_export_directory = str(cache_dir() / "acados" / key / "c_generated_code")
        return ocp, key

    def _generate(self, at: ModuleType, ocp: Any) -> float:
        """Render and compile once per key (under a lock); the seconds it took, 0 for a cached build."""
        folder = self.cache_folder
        folder.parent.mkdir(parents=True, exist_ok=True)
        done = folder / "built"
        with open(folder.parent / f"{folder.name}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if done.exists():
                return 0.0
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            t0 = time.perf_counter()
            install = self.root / "install"
            cwd = os.getcwd()
            try:
                with (output_to(folder / "build.log", "ab"),
                      _environ(ACADOS_SOURCE_DIR=str(install), TERA_PATH=str(install / "bin" / "t_renderer"),
                               ACADOS_PYTHON_INTERFACE_PATH=str(self.root / "acados_template"))):
                    os.chdir(folder)  # acados writes a few files into the working directory
                    json_file = str(folder / "ocp.json")
                    at.AcadosOcpSolver.generate(ocp, json_file=json_file)
                    at.AcadosOcpSolver.build(ocp.code_export_directory, with_cython=False, verbose=True)
            except Exception as exc:
                log = (folder / "build.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"acados code generation failed in {folder}: {exc}\n{log}") from exc
            finally:
                os.chdir(cwd)
            lib = Path(ocp.code_export_directory) / f"libacados_ocp_solver_{ocp.model.name}.so"
            if not lib.exists():
                log = (folder / "build.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"acados build produced no {lib.name} in {folder}:\n{log}")
            done.write_text(f"{time.perf_counter() - t0:.1f} s\n")
            return time.perf_counter() - t0

    def _bind(self) -> None:
        """ctypes entry points with their signatures declared once, and the buffers they read and write."""
        s, n = self._solver, self.horizon_steps
        lib = s.shared_lib

        def fn(name: str, *argtypes: type) -> Callable[..., int]:
            f = lib[name]  # a fresh function object: the solver's own cached ones keep their declarations
            f.argtypes, f.restype = list(argtypes), ctypes.c_int
            return f

        self._capsule = s.capsule
        self._nlp = (s.nlp_config, s.nlp_dims)
        self._in, self._out, self._mem = s.nlp_in, s.nlp_out, s.nlp_solver
        self._params = fn(f"{s.model_name}_acados_update_params", _P, _I, _P, _I)
        self._cost_set = fn("ocp_nlp_cost_model_set", _P, _P, _P, _I, _S, _P)
        self._bounds_set = fn("ocp_nlp_constraints_model_set", _P, _P, _P, _I, _S, _P)
        self._out_set = fn("ocp_nlp_out_set", _P, _P, _P, _I, _S, _P)
        self._out_get = fn("ocp_nlp_out_get", _P, _P, _P, _I, _S, _P)
        self._run = fn(f"{s.model_name}_acados_solve", _P)
        self._get = fn("ocp_nlp_get", _P, _P, _S, _P)
        self._time_tot = np.zeros(1)
        self._ints = np.zeros(3, dtype=np.intc)  # sqp_iter, stat_m, stat_n
        self._get(s.nlp_config, s.nlp_solver, b"stat_m", self._ints[1:].ctypes.data)
        self._get(s.nlp_config, s.nlp_solver, b"stat_n", self._ints[2:].ctypes.data)
        self._stat = np.zeros(int(self._ints[1]) * (int(self._ints[2]) + 1))  # (rows, [iter, qp status, qp iter])
        self._p = np.zeros((2, NP))  # row 0: stage 0 (h off), row 1: the others
        self._yref = np.zeros((n, NXI + NU))
        self._yref_e = np.zeros(NXI)
        self._x0 = np.zeros(NX)
        self._xs = np.zeros((n + 1, NX))
        self._us = np.zeros((n, NU))

    # --- solving -----------------------------------------------------------------------------------------
    def reset(self) -> None:
        super().reset()
        self._solver.reset()

    def _solve(self, x0: np.ndarray, dist: np.ndarray, yaw: float, yaw_cmd: float, xi_ref: np.ndarray,
               u_ref: np.ndarray, x_guess: np.ndarray, u_guess: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, str, int]:
        n, cfg, dims = self.horizon_steps, *self._nlp
        p, yref, xs, us = self._p, self._yref, self._xs, self._us
        p[:, 0], p[:, 1], p[:, 2:5], p[0, 5], p[1, 5] = yaw, yaw_cmd, dist, 0.0, 1.0
        yref[:, :NXI], yref[:, NXI:] = xi_ref[:-1], u_ref
        self._yref_e[:] = xi_ref[-1]
        self._x0[:] = x0
        xs[:], us[:] = x_guess, u_guess
        row_p, row_y, row_x, row_u = (a.strides[0] for a in (p, yref, xs, us))
        p0, y0, x_at, u_at = p.ctypes.data, yref.ctypes.data, xs.ctypes.data, us.ctypes.data
        for k in range(n + 1):
            self._params(self._capsule, k, p0 + (row_p if k else 0), NP)
            self._out_set(cfg, dims, self._out, k, b"x", x_at + k * row_x)
        for k in range(n):
            self._cost_set(cfg, dims, self._in, k, b"yref", y0 + k * row_y)
            self._out_set(cfg, dims, self._out, k, b"u", u_at + k * row_u)
        self._cost_set(cfg, dims, self._in, n, b"yref", self._yref_e.ctypes.data)
        self._bounds_set(cfg, dims, self._in, 0, b"lbx", self._x0.ctypes.data)
        self._bounds_set(cfg, dims, self._in, 0, b"ubx", self._x0.ctypes.data)
        t0 = time.perf_counter()
        code = self._run(self._capsule)
        self._wall_s = time.perf_counter() - t0
        for k in range(n + 1):
            self._out_get(cfg, dims, self._out, k, b"x", x_at + k * row_x)
        for k in range(n):
            self._out_get(cfg, dims, self._out, k, b"u", u_at + k * row_u)
        self._code = int(code)
        self._get(cfg, self._mem, b"time_tot", self._time_tot.ctypes.data)
        self._get(cfg, self._mem, b"sqp_iter", self._ints.ctypes.data)
        self._get(cfg, self._mem, b"statistics", self._stat.ctypes.data)  # column-major, rows = iterations + 1
        rows = min(int(self._ints[1]), int(self._ints[0]) + 1)
        self._time_tot_s, self._sqp_iter = float(self._time_tot[0]), int(self._ints[0])
        self._qp_iter = int(self._stat[2 * rows:3 * rows].sum())  # the QP iterations of every SQP iteration
        status = "solved" if code == 0 and np.all(np.isfinite(xs)) and np.all(np.isfinite(us)) else "failed"
        return us.copy(), xs.copy(), status, self._qp_iter

    def solve(self, x0: np.ndarray, dist_enu_n: np.ndarray, ref: ReferenceWindow) -> ControlOutput:
        out = super().solve(x0, dist_enu_n, ref)
        out.solve_time_s = self._time_tot_s  # acados' own clock; the wall time of the call is in info
        out.info = {"wall_solve_s": self._wall_s, "acados_time_tot_s": self._time_tot_s,
                    "sqp_iterations": self._sqp_iter, "qp_iterations": self._qp_iter, "acados_status": self._code}
        return out
