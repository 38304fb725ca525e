"""ctypes front of the compiled RTI library: one call per tick, no allocation per call."""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import numpy as np
from flyinghand.onboard.mpc.build import build_library
from flyinghand.onboard.mpc.model import IDX_TH, NU, NX
from flyinghand.onboard.mpc.ocp import IDX_BX, NG, NG_U, NP, MPCLimits, P, bounds, box_bounds
from flyinghand.shared.vehicle import VehicleParams

_dp = ctypes.POINTER(ctypes.c_double)
_ip = ctypes.POINTER(ctypes.c_int)

# HPIPM's return codes.
HPIPM_STATUS = {0: "ok", 1: "max_iter", 2: "min_step", 3: "nan"}


def _ptr(a: np.ndarray) -> ctypes._Pointer:
    return a.ctypes.data_as(_dp)


@dataclass
class RTIResult:
    status: int
    iterations: int
    lin_ms: float
    qp_ms: float
    """QP time: building HPIPM's structures plus the interior-point solve."""
    build_ms: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status in (0, 1)

    @property
    def name(self) -> str:
        return HPIPM_STATUS.get(self.status, f"error_{self.status}")


def shift_plan(xbar: np.ndarray, ubar: np.ndarray, elapsed: float, dt: float) -> None:
    """Advance a plan in place by the time that passed (one control period in lockstep): the
    next tick's linearisation point (and the acados reference's guess, ``bench mpc``)."""
    s = float(np.clip(elapsed / dt, 0.0, 1.0))
    xbar[:-1] += s * (xbar[1:] - xbar[:-1])
    ubar[:-1] += s * (ubar[1:] - ubar[:-1])
    q = xbar[:, 3:7]
    q /= np.linalg.norm(q, axis=1, keepdims=True)


class RTISolver:
    def __init__(
        self,
        params: VehicleParams,
        limits: MPCLimits,
        *,
        N: int,
        dt: float,
        iter_max: int = 20,
        tol: float = 1e-6,
        slack_quadratic: float = 1e3,
        slack_linear: float = 1e3,
        mu0: float = 1e3,
    ) -> None:
        self.N, self.dt = N, dt
        self._lib = ctypes.CDLL(str(build_library(params, limits, N, dt)))
        self._lib.fh_rti_create.restype = ctypes.c_void_p
        self._lib.fh_rti_create.argtypes = [ctypes.c_int] * 7 + [
            _ip,
            _dp,
            _dp,
            ctypes.c_int,
            _ip,
            _dp,
            _dp,
            ctypes.c_int,
            ctypes.c_double,
            _dp,
            _dp,
            ctypes.c_double,
            ctypes.c_double,
            ctypes.c_int,
            ctypes.c_double,
        ]
        self._lib.fh_rti_step.restype = ctypes.c_int
        self._lib.fh_rti_step.argtypes = [ctypes.c_void_p] + [_dp] * 6
        lb, ub = bounds(params, limits)
        idxbu = np.arange(6, 10, dtype=np.int32)
        lo = np.array(params.arm.theta_min, float)
        hi = np.array(params.arm.theta_max, float)
        idxbx = np.array(IDX_BX, dtype=np.int32)
        box_lo, box_hi = box_bounds(limits)
        self._keep = [lb, ub, idxbu, lo, hi, idxbx, box_lo, box_hi]  # C keeps no pointers,
        # but keep them alive through the call anyway
        self._handle = self._lib.fh_rti_create(
            N,
            NX,
            NU,
            NG,
            NG_U,
            NP,
            4,
            idxbu.ctypes.data_as(_ip),
            _ptr(lo),
            _ptr(hi),
            len(IDX_BX),
            idxbx.ctypes.data_as(_ip),
            _ptr(box_lo),
            _ptr(box_hi),
            P["floor"].start,
            params.base.gear_height,
            _ptr(lb),
            _ptr(ub),
            slack_quadratic,
            slack_linear,
            iter_max,
            tol,
        )
        if not self._handle:
            raise RuntimeError("fh_rti_create failed")
        self._lib.fh_rti_set_double.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_double]
        self._lib.fh_rti_set_int.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int]
        self.set("mu0", mu0)
        # The model's servo speed is (theta_cmd - theta) / beta: capping it at the motor's
        # no-load speed keeps the planned arm motion one the servos can make.
        step = np.array(params.arm.servo_max_speed) * np.array(params.arm.servo_time_constant)
        self._lib.fh_rti_set_theta_step.argtypes = [ctypes.c_void_p, _dp, ctypes.c_int]
        self._keep.append(step)
        self._lib.fh_rti_set_theta_step(self._handle, _ptr(step), IDX_TH.start)
        # Primal warm start from the previous QP's solution: 2-3 iterations in closed loop.
        self.set("warm_start", 1)
        self.xbar = np.zeros((N + 1, NX))
        self.ubar = np.zeros((N, NU))
        self.params = np.zeros((N + 1, NP))
        self.ee_pred = np.zeros((N + 1, 3))
        self._info = np.zeros(5)

    def set(self, field: str, value: float | int) -> None:
        """An HPIPM IPM argument by name (ints for iter_max, warm_start, pred_corr, ...)."""
        if isinstance(value, int) and not isinstance(value, bool):
            self._lib.fh_rti_set_int(self._handle, field.encode(), value)
        else:
            self._lib.fh_rti_set_double(self._handle, field.encode(), float(value))

    def step(self, x0: np.ndarray) -> RTIResult:
        """One RTI: linearise at (xbar, ubar), solve the QP, take the full step in place."""
        x0 = np.ascontiguousarray(x0, dtype=float)
        code = self._lib.fh_rti_step(
            self._handle,
            _ptr(x0),
            _ptr(self.xbar),
            _ptr(self.ubar),
            _ptr(self.params),
            _ptr(self.ee_pred),
            _ptr(self._info),
        )
        status = int(self._info[0]) if code >= 0 else code
        return RTIResult(
            status,
            int(self._info[1]),
            float(self._info[2]),
            float(self._info[3]),
            float(self._info[4]),
        )
