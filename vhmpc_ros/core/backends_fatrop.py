"""The LGL multi-phase NLP in FATROP's stage-wise form.

FATROP (a structure-exploiting interior-point method for optimal control) wants
the variables ordered stage by stage, x_0, u_0, x_1, u_1, ..., x_K, with dynamics
x_k+1 = F(x_k, u_k) and path constraints of stage k in (x_k, u_k) only. One LGL
phase is one stage here: its state is the knot state (12) where it starts; its
"control" is everything else of the phase: the duration T_k, the interior node
states, a copy of the end knot, and the node controls. The collocation defects of
phase k are stage k's path constraints; the dynamics x_k+1 = (copy of the end knot)
close the gap. The NLP is the same as ``WaypointOcp``'s (same cost, defects and
bounds); only its layout differs, so everything outside (packing, warm starts,
multipliers, costates) keeps ``WaypointOcp``'s layout and this class permutes at the
solver call.

Measured (docs/performance.md): it reaches IPOPT's optimum of the thesis mission,
but at about 23 ms per iteration against IPOPT's 3-6: an LGL phase is one dense
stage (nu = 133, 108 path equalities at N = 8), and FATROP's Riccati recursion
factors each stage's dense blocks, where MUMPS exploits their sparsity. Not the default.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from vhmpc_ros.core.ocp import WaypointOcp
from vhmpc_ros.core.params import NU, NX


class FatropOcp(WaypointOcp):
    """``WaypointOcp`` solved by FATROP in the stage-wise layout."""

    def _build(self) -> None:
        k_ph = self.settings.n_phases
        n_t = k_ph
        nx_tot = NX * self.n_state_cols

        def x_index(col: int) -> np.ndarray:  # entries of state column col in the w layout
            return n_t + NX * col + np.arange(NX)

        def u_index(col: int) -> np.ndarray:
            return n_t + nx_tot + NU * col + np.arange(NU)

        # z_of_w[j]: the w entry that z entry j holds; copy[j]: True for the end-knot copies.
        z_of_w, copy, nx_list, nu_list, ng_list = [], [], [], [], []
        for k, n in enumerate(self.phase_nodes):
            xs, us = self._x_start[k], self._u_start[k]
            z_of_w.extend(x_index(xs))
            copy.extend([False] * NX)
            control = [np.array([k])] + [x_index(xs + i) for i in range(1, n)]
            control_copy = [np.zeros(1, bool)] + [np.zeros(NX, bool)] * (n - 1)
            control += [x_index(xs + n)]
            control_copy += [np.ones(NX, bool)]
            control += [u_index(us + i) for i in range(n + 1)]
            control_copy += [np.zeros(NU, bool)] * (n + 1)
            z_of_w.extend(np.concatenate(control))
            copy.extend(np.concatenate(control_copy))
            nx_list.append(NX)
            nu_list.append(int(sum(c.size for c in control)))
            ng_list.append(NX * (n + 1))
        z_of_w.extend(x_index(self.n_state_cols - 1))
        copy.extend([False] * NX)
        nx_list.append(NX)
        nu_list.append(0)
        ng_list.append(0)
        self._z_of_w = np.asarray(z_of_w, int)
        self._copy = np.asarray(copy, bool)
        w_pos = np.empty(self.n_vars, int)  # the z entry holding each w entry (not the copy)
        w_pos[self._z_of_w[~self._copy]] = np.flatnonzero(~self._copy)
        self._w_pos = w_pos

        z = ca.SX.sym("z", self._z_of_w.size)
        gamma = ca.SX.sym("gamma")
        g, g_rows, cost = [], [], 0
        row = 0
        z_start = 0
        for k, n in enumerate(self.phase_nodes):
            size = NX + nu_list[k]
            zk = z[z_start : z_start + size]
            t_k = zk[NX]
            states = [zk[0:NX]] + [zk[NX + 1 + NX * i : NX + 1 + NX * (i + 1)] for i in range(n)]
            u0 = NX + 1 + NX * n
            controls = [zk[u0 + NU * i : u0 + NU * (i + 1)] for i in range(n + 1)]
            g_k, cost_k = self._phase_terms(k, t_k, ca.horzcat(*states), ca.horzcat(*controls), gamma)
            z_next = z[z_start + size : z_start + size + NX]
            g += [z_next - states[-1], g_k]
            g_rows.append(np.arange(row + NX, row + NX + g_k.shape[0]))
            row += g_k.shape[0] + NX
            cost += cost_k
            z_start += size
        self._g_pos = np.concatenate(g_rows)  # the z-layout row of each w-layout defect
        self._n_gz = row
        nlp = {"x": z, "p": gamma, "f": cost, "g": ca.vertcat(*g)}
        s = self.settings
        opts = {
            "print_time": False,
            "structure_detection": "manual",
            "nx": nx_list,
            "nu": nu_list,
            "ng": ng_list,
            "N": k_ph,
            "expand": True,
            "fatrop": {"print_level": 0, "tol": s.tol, "max_iter": s.max_iter},
        }  # fmt: skip
        self._solver = _Permuted(ca.nlpsol("vhmpc_fatrop", "fatrop", nlp, opts), self)
        self._n_g = int(self._g_pos.size)


class _Permuted:
    """Calls the FATROP solver with WaypointOcp-layout arguments and returns results in that layout."""

    def __init__(self, solver: ca.Function, ocp: FatropOcp) -> None:
        self._solver = solver
        self._ocp = ocp

    def __call__(self, **args: object) -> dict[str, np.ndarray]:
        ocp = self._ocp
        zw, cp = ocp._z_of_w, ocp._copy
        z_args = {"p": args["p"], "lbg": 0.0, "ubg": 0.0}
        z_args["x0"] = np.asarray(args["x0"], float)[zw]
        lbx = np.asarray(args["lbx"], float)[zw]
        ubx = np.asarray(args["ubx"], float)[zw]
        lbx[cp], ubx[cp] = -np.inf, np.inf
        z_args["lbx"], z_args["ubx"] = lbx, ubx
        if "lam_x0" in args:
            lam_x = np.asarray(args["lam_x0"], float)[zw]
            lam_x[cp] = 0.0
            z_args["lam_x0"] = lam_x
            lam_g = np.zeros(ocp._n_gz)
            lam_g[ocp._g_pos] = np.asarray(args["lam_g0"], float)
            z_args["lam_g0"] = lam_g
        res = self._solver(**z_args)
        return {
            "x": np.asarray(res["x"]).ravel()[ocp._w_pos],
            "f": res["f"],
            "g": np.asarray(res["g"]).ravel()[ocp._g_pos],
            "lam_g": np.asarray(res["lam_g"]).ravel()[ocp._g_pos],
            "lam_x": np.asarray(res["lam_x"]).ravel()[ocp._w_pos],
        }

    def stats(self) -> dict:
        """Return the last call's statistics, its outcome named as IPOPT names it (``status_from_ipopt``)."""
        stats = dict(self._solver.stats())
        if stats.get("success"):
            stats["return_status"] = "Solve_Succeeded"
        elif int(stats.get("iter_count", 0)) >= self._ocp.settings.max_iter:
            stats["return_status"] = "Maximum_Iterations_Exceeded"
        else:
            stats["return_status"] = f"fatrop status {stats.get('return_status')}"
        return stats
