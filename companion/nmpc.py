"""The per-agent ND-MPC controller: built once, solved every step, never without a safe input.

Pure: numbers in, numbers out. The only clock read is the duration of the solve, for the
result object; the deadline is a number the caller gives.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from .nmpc_problem import FAR_AWAY, CollisionForm, ParamLayout, ProblemShape
from .solver_backend import MAX_SQP_ITER, CompiledSolver, load_solver

FEAS_TOL = 1e-6
BOUND_TOL = 1e-9


@dataclass(frozen=True)
class Weights:
    rho: tuple[float, float, float, float] = (10.0, 10.0, 10.0, 200.0)
    mu: float = 0.5
    sigma: float = 1.0
    lam: float = 0.4

    def as_array(self) -> np.ndarray:
        return np.array([*self.rho, self.mu, self.sigma, self.lam], dtype=float)


@dataclass(frozen=True)
class Limits:
    """Physical limits: velocity (m/s, m/s, m/s, rad/s) and its rate (per s)."""

    velocity: tuple[float, float, float, float] = (2.5, 2.5, 2.5, 0.075)
    acceleration: tuple[float, float, float, float] = (0.25, 0.25, 0.25, 0.005)

    def u_max(self, ts: float) -> np.ndarray:
        return np.asarray(self.velocity, dtype=float) * ts

    def du_max(self, ts: float) -> np.ndarray:
        return np.asarray(self.acceleration, dtype=float) * ts * ts


@dataclass(frozen=True)
class ControllerConfig:
    ts: float
    horizon: int
    weights: Weights = Weights()
    limits: Limits = Limits()
    safe_distance: float = 0.75
    collision: CollisionForm = CollisionForm.SOFT

    def base_radius(self) -> float:
        """d plus what another vehicle's speed can change within one step (NDMPC.md)."""
        a = np.asarray(self.limits.acceleration)
        return self.safe_distance + float(np.hypot(a[0], a[1])) * self.ts * self.ts


@dataclass(frozen=True)
class Broadcast:
    """What a vehicle sent at k-1: its configuration then and its plan u_{k-1..k+p-2|k-1}."""

    q: np.ndarray
    plan: np.ndarray  # (p, 4) normalised inputs; plan[0] is the input it applied at k-1


@dataclass(frozen=True)
class Neighbour:
    broadcast: Broadcast
    radius: float  # the caller grows it with the age of the data


class Fallback(StrEnum):
    NONE = "none"
    SHIFTED_PLAN = "shifted_plan"
    BRAKE = "brake"


@dataclass(frozen=True)
class NmpcResult:
    inputs: np.ndarray  # (p, 4): the plan; inputs[0] is to be applied now
    success: bool
    cost: float
    iterations: int
    solve_time_s: float
    fallback: Fallback = Fallback.NONE
    reason: str = ""
    max_violation: float = 0.0
    margin_used_m: float = 0.0  # soft form: how much of the safety margin the plan gives up
    converged: bool = True  # False: the SQP stopped at its iteration limit on a feasible plan

    @property
    def u0(self) -> np.ndarray:
        return self.inputs[0]


def _match_horizon(plan: np.ndarray, p: int) -> np.ndarray:
    """A peer's plan on this agent's horizon: cut, or held at its last input."""
    if len(plan) == p:
        return plan
    plan = np.asarray(plan, dtype=float).reshape(-1, 4)
    if len(plan) >= p:
        return plan[:p]
    return np.vstack([plan, np.repeat(plan[-1:], p - len(plan), axis=0)])


def brake_plan(u_applied: np.ndarray, du_max: np.ndarray, u_max: np.ndarray, p: int) -> np.ndarray:
    """Each component towards zero as fast as the rate bound allows: inside every bound
    whenever the applied input was inside its box."""
    u = np.clip(u_applied, -u_max, u_max)
    out = np.empty((p, 4))
    for h in range(p):
        u = np.sign(u) * np.maximum(np.abs(u) - du_max, 0.0)
        out[h] = u
    return out


@dataclass
class _Memory:
    plan: np.ndarray | None = None  # the plan broadcast at k-1
    lam_x: np.ndarray | None = None
    lam_g: np.ndarray | None = None


class AgentController:
    """One agent's solver for a fixed shape; `solve` once per step.

    The hot path writes straight into the compiled solver's parameter buffer through views
    made once here: at this problem size numpy's per-call overhead is as large as the solve.
    """

    def __init__(
        self,
        config: ControllerConfig,
        n_others: int,
        d_bar: Sequence[float],
        *,
        cache_dir: Path | None = None,
        timer: Callable[[], float] = time.perf_counter,
        solver: CompiledSolver | None = None,
    ):
        self.config = config
        self.shape = shape = ProblemShape(config.horizon, n_others, config.collision)
        self.solver = sol = solver or load_solver(shape, cache_dir)
        p, m, n_u = shape.horizon, shape.n_others, shape.n_u
        lay = ParamLayout(shape).slices()
        buf = sol.p
        self._v_q_self = buf[lay["q_self"]]
        self._v_u_applied = buf[lay["u_applied"]]
        self._v_prev_plan = buf[lay["u_prev_plan"]].reshape(p - 1, 4)
        self._v_q_leader = buf[lay["q_leader_prev"]]
        self._v_leader_plan = buf[lay["u_leader_plan"]].reshape(p, 4)
        self._v_d_bar = buf[lay["d_bar"]]
        self._v_q_others = buf[lay["q_others_prev"]].reshape(m, 4)
        self._v_others_plan = buf[lay["u_others_plan"]].reshape(m, p, 4)
        self._v_radius = buf[lay["radius"]]
        buf[lay["weights"]] = config.weights.as_array()
        self._timer = timer
        self._mem = _Memory()
        self._u_max = config.limits.u_max(config.ts)
        self._du_max = config.limits.du_max(config.ts)
        nb = shape.n_blocks
        self._starts = np.asarray(shape.block_starts)
        self._block_of = np.repeat(np.arange(nb), shape.blocks)
        self._lb_du = np.tile(-self._du_max, nb)
        self._ub_du = np.tile(self._du_max, nb)
        # Constant bounds: magnitude rows, collision rows, and the soft form's slacks (any
        # intrusion is allowed at a price, so the soft problem is always feasible).
        sol.lbg[: shape.n_mag] = -np.tile(self._u_max, nb - 1)
        sol.ubg[: shape.n_mag] = np.tile(self._u_max, nb - 1)
        sol.lbg[shape.n_mag :], sol.ubg[shape.n_mag :] = 0.0, np.inf
        sol.lbx[n_u:], sol.ubx[n_u:] = 0.0, np.inf
        self.set_d_bar(d_bar)

    def set_d_bar(self, d_bar: Sequence[float]) -> None:
        self.d_bar = np.asarray(d_bar, dtype=float)
        self._v_d_bar[:] = self.d_bar

    def reset(self) -> None:
        """Forget the previous plan (rejoining from the current state)."""
        self._mem = _Memory()

    @property
    def u_max(self) -> np.ndarray:
        return self._u_max

    @property
    def du_max(self) -> np.ndarray:
        return self._du_max

    def solve(
        self,
        q_self: Sequence[float],
        u_applied: Sequence[float],
        leader: Broadcast,
        others: Sequence[Neighbour] = (),
        *,
        deadline_s: float | None = None,
        force_failure: str | None = None,
    ) -> NmpcResult:
        """Solve for the next plan from what the leader and the others broadcast at k-1."""
        m, p = self.shape.n_others, self.shape.horizon
        if len(others) > m:
            raise ValueError(f"{len(others)} neighbours given, the solver has {m} slots")
        t0 = self._timer()
        qo, uo, radius = self._v_q_others, self._v_others_plan, self._v_radius
        for i, nb in enumerate(others):
            qo[i] = nb.broadcast.q
            uo[i] = _match_horizon(nb.broadcast.plan, p)
            radius[i] = nb.radius
        n = len(others)
        if n < m:  # empty slots: parked far away with no radius
            qo[n:] = (FAR_AWAY, 0.0, 0.0, 0.0)
            uo[n:] = 0.0
            radius[n:] = 0.0
        self._v_q_leader[:] = leader.q
        self._v_leader_plan[:] = _match_horizon(leader.plan, p)
        return self._solve_filled(q_self, u_applied, t0, deadline_s, force_failure)

    def _solve_filled(self, q_self, u_applied, t0, deadline_s, force_failure) -> NmpcResult:
        shape, sol = self.shape, self.solver
        p, n_u = shape.horizon, shape.n_u
        u_applied = np.asarray(u_applied, dtype=float)
        self._v_q_self[:] = q_self
        self._v_u_applied[:] = u_applied
        prev = self._mem.plan if self._mem.plan is not None else np.tile(u_applied, (p, 1))
        self._v_prev_plan[:] = prev[1:]  # u_{k..k+p-2|k-1}, for the lambda term
        # Increment boxes are the rate bounds; the first stage's also holds the magnitude
        # bound, both against the input actually applied.
        lb, ub = sol.lbx, sol.ubx
        lb[:n_u], ub[:n_u] = self._lb_du, self._ub_du
        lo0 = np.maximum(-self._du_max, -self._u_max - u_applied)
        lb[:4] = lo0
        ub[:4] = np.maximum(np.minimum(self._du_max, self._u_max - u_applied), lo0)
        x0 = sol.x0
        shifted = prev[np.minimum(self._starts + 1, p - 1)]  # the shifted plan at block starts
        x0[:n_u] = np.diff(shifted, axis=0, prepend=u_applied[None]).ravel()
        x0[n_u:] = 0.0
        np.clip(x0, lb, ub, out=x0)
        if self._mem.lam_x is None:
            sol.lam_x0[:] = 0.0
            sol.lam_g0[:] = 0.0

        raw = sol.solve()
        elapsed = self._timer() - t0
        viol = max(
            float(np.max(np.maximum(lb - raw.x, raw.x - ub))),
            float(np.max(np.maximum(sol.lbg - raw.g, raw.g - sol.ubg), initial=0.0)),
        )
        reason = ""
        if force_failure:
            reason = force_failure
        elif raw.status != 0 or not np.isfinite(viol):
            reason = f"solver status {raw.status}"
        elif viol > FEAS_TOL:
            reason = f"infeasible (violation {viol:.2e})"
        elif deadline_s is not None and elapsed > deadline_s:
            reason = f"deadline ({elapsed * 1e3:.2f} ms > {deadline_s * 1e3:.2f} ms)"
        if not reason:
            plan = self._expand(raw.x, u_applied)
            sol.lam_x0[:] = raw.lam_x  # warm duals for the next solve
            sol.lam_g0[:] = raw.lam_g
            self._mem.lam_x = raw.lam_x
            self._mem.plan = plan
            used = float(np.max(raw.x[n_u:], initial=0.0))
            return NmpcResult(
                plan,
                True,
                raw.f,
                raw.iterations,
                elapsed,
                max_violation=viol,
                margin_used_m=used,
                converged=raw.iterations < MAX_SQP_ITER,
            )
        fb_plan, kind = self._fallback(prev, u_applied)
        self._mem = _Memory(plan=fb_plan)
        return NmpcResult(fb_plan, False, raw.f, raw.iterations, self._timer() - t0, kind, reason, max_violation=viol)

    def _expand(self, x: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        """Block increments -> the per-step plan u_{k..k+p-1|k}."""
        per_block = u_applied + np.cumsum(x[: self.shape.n_u].reshape(-1, 4), axis=0)
        return per_block[self._block_of]

    def _to_x(self, plan: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        """A per-step plan -> block increments (its value at each block start)."""
        x = np.zeros(self.shape.n_x)
        x[: self.shape.n_u] = np.diff(plan[self._starts], axis=0, prepend=u_applied[None]).ravel()
        return x

    def _fallback(self, prev: np.ndarray, u_applied: np.ndarray) -> tuple[np.ndarray, Fallback]:
        """The previous plan shifted one step (braking at its end) when it still fits every
        bound and keeps clear of the others; otherwise brake."""
        p = self.shape.horizon
        if self._mem.plan is not None and p > 1:
            tail = brake_plan(prev[-1], self._du_max, self._u_max, 1)
            cand = np.vstack([prev[1:], tail])
            if within_bounds(cand, u_applied, self._u_max, self._du_max):
                g = self.solver.constraints(self._to_x(cand, u_applied))
                if np.all(g[self.shape.n_mag :] >= -FEAS_TOL):
                    return cand, Fallback.SHIFTED_PLAN
        return brake_plan(u_applied, self._du_max, self._u_max, p), Fallback.BRAKE


def within_bounds(plan: np.ndarray, u_applied: np.ndarray, u_max: np.ndarray, du_max: np.ndarray) -> bool:
    """Every input and every change (the first against the applied input) inside its bound."""
    steps = np.diff(np.vstack([u_applied, plan]), axis=0)
    return bool(np.all(np.abs(plan) <= u_max + BOUND_TOL) and np.all(np.abs(steps) <= du_max + BOUND_TOL))
