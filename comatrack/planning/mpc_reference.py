"""An independent solve of the MPC filter's QP with casadi ``nlpsol`` + ipopt (for tests and benchmarks).

The problem is written directly from casadi symbols (model, Jacobians, keep-out linearisation), not from
the sparse matrices the OSQP path assembles, so agreement between the two checks the assembly. It is
built once per configuration; each :meth:`IpoptReference.solve` only sets the parameter vector.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from comatrack.planning.kinematics import casadi_step
from comatrack.planning.mpc import MOVING_DISCS, Linearization, MPCConfig


class IpoptReference:
    """ipopt on the same linearised QP as :class:`~comatrack.planning.mpc.MPCSafetyFilter`."""

    def __init__(self, config: MPCConfig | None = None, tol: float = 1e-10) -> None:
        self.config = cfg = config or MPCConfig()
        H, M = cfg.horizon, cfg.n_obstacle_points
        R = H * (MOVING_DISCS + M)
        self.n_rows = R
        row_step = np.repeat(np.arange(1, H + 1), MOVING_DISCS + M)
        X, U, S = ca.SX.sym("X", 3, H), ca.SX.sym("U", 3, H), ca.SX.sym("S", H)  # one slack per step
        Xb, Ub = ca.SX.sym("Xb", 3, H), ca.SX.sym("Ub", 3, H)
        C, radius, active = ca.SX.sym("C", 2, R), ca.SX.sym("radius", R), ca.SX.sym("active", R)
        anchor = ca.SX.sym("anchor", 2, R)
        v0, Up, Xp = ca.SX.sym("v0", 3), ca.SX.sym("Up", 3, H), ca.SX.sym("Xp", 3, H)
        step = casadi_step(cfg.dt)
        wu = ca.DM(list(cfg.weight_velocity))
        cost = 0
        constraints, lbg, ubg = [], [], []
        for k in range(H):
            x_prev = ca.DM.zeros(3) if k == 0 else X[:, k - 1]
            xb_prev = ca.DM.zeros(3) if k == 0 else Xb[:, k - 1]
            nxt = step(xb_prev, Ub[:, k])
            A = ca.jacobian(nxt, xb_prev) if k else ca.DM.zeros(3, 3)
            B = ca.jacobian(nxt, Ub[:, k])
            model = nxt + ca.mtimes(A, x_prev - xb_prev) + ca.mtimes(B, U[:, k] - Ub[:, k])
            constraints.append(X[:, k] - model)
            lbg += [0.0] * 3
            ubg += [0.0] * 3
            du = U[:, k] - Up[:, k]
            cost += ca.dot(wu * du, du)
            cost += cfg.weight_position * ca.sumsqr(X[:2, k] - Xp[:2, k]) + cfg.weight_heading * (X[2, k] - Xp[2, k]) ** 2
            u_prev = v0 if k == 0 else U[:, k - 1]
            constraints.append(U[:, k] - u_prev)
            dv = [a * cfg.dt for a in cfg.max_accel]
            lbg += [-d for d in dv]
            ubg += dv
        for j in range(R):
            k = int(row_step[j]) - 1
            pb = anchor[:, j]
            gap = pb - C[:, j]
            dist = ca.norm_2(gap)
            linear = dist + ca.dot(gap / dist, X[:2, k] - pb) + S[k] - radius[j]
            constraints.append(ca.if_else(active[j] > 0.5, linear, 0))
            lbg.append(0.0)
            ubg.append(np.inf)
        cost += cfg.slack_linear * ca.sum1(S) + cfg.slack_quadratic * ca.sumsqr(S)
        z = ca.vertcat(ca.vec(X), ca.vec(U), S)
        p = ca.vertcat(ca.vec(Xb), ca.vec(Ub), ca.vec(C), radius, active, v0, ca.vec(Up), ca.vec(Xp), ca.vec(anchor))
        nlp = {"x": z, "p": p, "f": cost, "g": ca.vertcat(*constraints)}
        options = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": tol,
                   "ipopt.max_iter": 200}
        self._solver = ca.nlpsol("mpc_reference", "ipopt", nlp, options)
        vmax = np.tile(np.asarray(cfg.max_speed, float), H)
        self._lbx = np.concatenate([np.full(3 * H, -np.inf), -vmax, np.zeros(H)])
        self._ubx = np.concatenate([np.full(3 * H, np.inf), vmax, np.full(H, cfg.max_slack)])
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)

    def solve(self, lin: Linearization) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """``(u (H, 3), x (H, 3), slack (H,), success)`` for the QP instance ``lin``."""
        H = self.config.horizon
        # casadi vec() is column-major: a (3, H) symbol takes the (H, 3) arrays row by row
        p = np.concatenate([lin.x_bar[1:].reshape(-1), lin.u_bar.reshape(-1), lin.centres.reshape(-1), lin.radii,
                            lin.active.astype(float), lin.v0, lin.u_prop.reshape(-1), lin.x_prop.reshape(-1),
                            lin.anchors.reshape(-1)])
        x0 = np.concatenate([lin.x_bar[1:].reshape(-1), lin.u_bar.reshape(-1), np.zeros(H)])
        out = self._solver(x0=x0, p=p, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg)
        z = np.asarray(out["x"]).reshape(-1)
        success = bool(self._solver.stats()["success"])
        return z[3 * H:6 * H].reshape(H, 3), z[:3 * H].reshape(H, 3), z[6 * H:], success
