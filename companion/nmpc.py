"""The per-agent ND-MPC controller: built once, solved every step, never without a safe input.

Pure: numbers in, numbers out. The only clock read is the duration of the solve, for the
result object; the deadline is a number the caller gives.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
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

    @property
    def u0(self) -> np.ndarray:
        return self.inputs[0]


def _match_horizon(plan: np.ndarray, p: int) -> np.ndarray:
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
    """One agent's solver for a fixed shape; `solve` once per step."""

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
        self.shape = ProblemShape(config.horizon, n_others, config.collision)
        self.solver = solver or load_solver(self.shape, cache_dir)
        self.layout = ParamLayout(self.shape).slices()
        self.d_bar = np.asarray(d_bar, dtype=float)
        self._timer = timer
        self._mem = _Memory()
        self._u_max = config.limits.u_max(config.ts)
        self._du_max = config.limits.du_max(config.ts)
        self._weights = config.weights.as_array()

    def set_d_bar(self, d_bar: Sequence[float]) -> None:
        self.d_bar = np.asarray(d_bar, dtype=float)

    def reset(self) -> None:
        """Forget the previous plan (rejoining from the current state)."""
        self._mem = _Memory()

    @property
    def u_max(self) -> np.ndarray:
        return self._u_max

    @property
    def du_max(self) -> np.ndarray:
        return self._du_max

    def _fill(self, q_self, u_applied, leader: Broadcast, others: Sequence[Neighbour]) -> np.ndarray:
        p, m = self.shape.horizon, self.shape.n_others
        if len(others) > m:
            raise ValueError(f"{len(others)} neighbours given, the solver has {m} slots")
        s, buf = self.layout, self.solver.p
        buf[s["q_self"]] = q_self
        buf[s["u_applied"]] = u_applied
        prev = self._mem.plan if self._mem.plan is not None else np.repeat(u_applied[None], p, axis=0)
        buf[s["u_prev_plan"]] = prev[1:].ravel()  # u_{k..k+p-2|k-1}
        buf[s["q_leader_prev"]] = leader.q
        buf[s["u_leader_plan"]] = _match_horizon(leader.plan, p).ravel()
        buf[s["d_bar"]] = self.d_bar
        buf[s["weights"]] = self._weights
        qo = np.zeros((m, 4))
        qo[:, 0] = FAR_AWAY
        uo = np.zeros((m, p, 4))
        radius = np.zeros(m)
        for i, nb in enumerate(others):
            qo[i] = nb.broadcast.q
            uo[i] = _match_horizon(nb.broadcast.plan, p)
            radius[i] = nb.radius
        buf[s["q_others_prev"]] = qo.ravel()
        buf[s["u_others_plan"]] = uo.ravel()
        buf[s["radius"]] = radius
        return prev

    def _box(self, u_applied: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Input boxes; the first stage's also holds its rate bound against the input actually
        applied, so that bound never sits as a separate row beside the box."""
        p = self.shape.horizon
        lb = np.tile(-self._u_max, p)
        ub = np.tile(self._u_max, p)
        lo0 = np.maximum(-self._u_max, u_applied - self._du_max)
        hi0 = np.minimum(self._u_max, u_applied + self._du_max)
        lb[:4], ub[:4] = lo0, np.maximum(hi0, lo0)
        return lb, ub

    def _to_x(self, plan: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        x = np.zeros(self.shape.n_x)
        x[: self.shape.n_u] = plan.ravel()
        return x

    @staticmethod
    def _to_plan(x: np.ndarray, u_applied: np.ndarray, p: int) -> np.ndarray:
        return x[: 4 * p].reshape(p, 4).copy()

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
        t0 = self._timer()
        shape, sol = self.shape, self.solver
        p, n_u = shape.horizon, shape.n_u
        q_self = np.asarray(q_self, dtype=float)
        u_applied = np.asarray(u_applied, dtype=float)
        prev = self._fill(q_self, u_applied, leader, others)
        lb, ub = self._box(u_applied)
        sol.lbx[:n_u], sol.ubx[:n_u] = lb, ub
        # Soft form: any intrusion is allowed at a price, so the problem is always feasible.
        sol.lbx[n_u:], sol.ubx[n_u:] = 0.0, np.inf
        sol.lbg[: shape.n_rate] = -np.tile(self._du_max, p - 1)
        sol.ubg[: shape.n_rate] = np.tile(self._du_max, p - 1)
        sol.lbg[shape.n_rate :], sol.ubg[shape.n_rate :] = 0.0, np.inf
        shifted = np.vstack([prev[1:], prev[-1:]])
        sol.x0[:] = np.clip(self._to_x(shifted, u_applied), sol.lbx, sol.ubx)
        sol.lam_x0[:] = self._mem.lam_x if self._mem.lam_x is not None else 0.0
        sol.lam_g0[:] = self._mem.lam_g if self._mem.lam_g is not None else 0.0

        raw = sol.solve()
        elapsed = self._timer() - t0
        plan = self._to_plan(raw.x, u_applied, p)
        viol = self._violation(raw.x, raw.g)
        reason = ""
        if force_failure:
            reason = force_failure
        elif raw.status != 0 or not np.all(np.isfinite(raw.x)):
            reason = f"solver status {raw.status}"
        elif viol > FEAS_TOL:
            reason = f"infeasible (violation {viol:.2e})"
        elif raw.iterations >= MAX_SQP_ITER:
            reason = "iteration limit"
        elif deadline_s is not None and elapsed > deadline_s:
            reason = f"deadline ({elapsed * 1e3:.2f} ms > {deadline_s * 1e3:.2f} ms)"
        if not reason:
            self._mem.lam_x, self._mem.lam_g = raw.lam_x, raw.lam_g
            self._mem.plan = plan
            used = float(np.max(raw.x[n_u:], initial=0.0))
            return NmpcResult(plan, True, raw.f, raw.iterations, elapsed, max_violation=viol, margin_used_m=used)
        fb_plan, kind = self._fallback(prev, u_applied)
        self._mem = _Memory(plan=fb_plan)
        return NmpcResult(
            fb_plan, False, raw.f, raw.iterations, self._timer() - t0, kind, reason, max_violation=viol
        )

    def _violation(self, x: np.ndarray, g: np.ndarray) -> float:
        s, sol = self.shape, self.solver
        v = max(
            float(np.max(sol.lbx - x, initial=0.0)),
            float(np.max(x - sol.ubx, initial=0.0)),
            float(np.max(sol.lbg - g, initial=0.0)),
            float(np.max(g - sol.ubg, initial=0.0)),
        )
        return v if np.isfinite(v) else np.inf

    def _fallback(self, prev: np.ndarray, u_applied: np.ndarray) -> tuple[np.ndarray, Fallback]:
        """The previous plan shifted one step (braking at its end) when it still fits every
        bound and keeps clear of the others; otherwise brake."""
        p = self.shape.horizon
        if self._mem.plan is not None and p > 1:
            tail = brake_plan(prev[-1], self._du_max, self._u_max, 1)
            cand = np.vstack([prev[1:], tail])
            if within_bounds(cand, u_applied, self._u_max, self._du_max):
                g = self.solver.constraints(self._to_x(cand, u_applied))
                if np.all(g[self.shape.n_rate :] >= -FEAS_TOL):
                    return cand, Fallback.SHIFTED_PLAN
        return brake_plan(u_applied, self._du_max, self._u_max, p), Fallback.BRAKE


def within_bounds(plan: np.ndarray, u_applied: np.ndarray, u_max: np.ndarray, du_max: np.ndarray) -> bool:
    """Every input and every change (the first against the applied input) inside its bound."""
    steps = np.diff(np.vstack([u_applied, plan]), axis=0)
    return bool(np.all(np.abs(plan) <= u_max + BOUND_TOL) and np.all(np.abs(steps) <= du_max + BOUND_TOL))
