"""Reference solver: the identical NLP written in CasADi and solved by IPOPT (float64, host side).

Used by the tests and the benchmarks to judge :func:`mpchgg_jax.mpc.solve`. CasADi is a dev
dependency, imported here on first use. Unlike the JAX solver this keeps the slack ξ as variables
and the velocity/workspace bounds as hard constraints (the textbook form of paper §IV-C).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from mpchgg_jax.mpc.config import MPCConfig
from mpchgg_jax.mpc.model import rollout_matrices


@dataclasses.dataclass
class ReferenceResult:
    inputs: np.ndarray  # (H, 3) m/s²
    slack: np.ndarray  # (H,)
    cost: float  # IPOPT's objective
    success: bool  # IPOPT reports a (locally) optimal, feasible point
    seconds: float  # wall time of the solve call
    iterations: int


class IpoptReference:
    """Builds the CasADi NLP of a config once; :meth:`solve` takes the same arrays as ``solve``."""

    def __init__(self, config: MPCConfig, *, tol: float = 1e-8, max_iter: int = 1000):
        import casadi as ca

        self.config = config
        H, O = config.horizon, config.num_obstacles
        axes = [0, 1] if config.planar else [0, 1, 2]
        d = len(axes)
        self.axes = axes
        steps, mp, mv = rollout_matrices(H, config.dt)
        a = ca.SX.sym("a", H, d)
        xi = ca.SX.sym("xi", H)
        x0 = ca.SX.sym("x0", 6)
        goal = ca.SX.sym("goal", 3)
        cen = ca.SX.sym("cen", H * O * 3)
        half = ca.SX.sym("half", O * 3)
        p0 = ca.vertcat(*[x0[i] for i in axes]).T  # (1, d)
        v0 = ca.vertcat(*[x0[3 + i] for i in axes]).T
        P = ca.repmat(p0, H, 1) + ca.DM(steps[:, None]) @ v0 + ca.DM(mp) @ a
        V = ca.repmat(v0, H, 1) + ca.DM(mv) @ a
        g_rel = ca.vertcat(*[goal[i] for i in axes]).T
        E = P - ca.repmat(g_rel, H, 1)
        J = (config.w_pos * ca.sumsqr(E) + config.w_input * ca.sumsqr(a / config.a_max)
             + config.w_slack * ca.sumsqr(xi) + config.w_terminal_vel * ca.sumsqr(V[H - 1, :]))
        cons, lbg, ubg = [], [], []
        lo, hi = np.asarray(config.workspace_low), np.asarray(config.workspace_high)
        for k in range(H):
            for j, ax in enumerate(axes):
                cons += [V[k, j], P[k, j]]
                lbg += [-config.v_max, lo[ax]]
                ubg += [config.v_max, hi[ax]]
            for i, shape in enumerate(config.shapes):
                delta = [P[k, j] - cen[(k * O + i) * 3 + ax] for j, ax in enumerate(axes)]
                if shape == "cube":
                    h = sum(dd * dd for dd in delta) / config.cube_radius ** 2
                else:
                    x = [ca.fabs(dd) / (half[i * 3 + ax] + config.margins[i][ax]) for dd, ax in zip(delta, axes)]
                    e = [ca.exp(config.alpha * xx) for xx in x]
                    h = sum(xx * ee for xx, ee in zip(x, e)) / sum(e)
                cons.append(h + xi[k])
                lbg.append(1.0)
                ubg.append(ca.inf)
        z = ca.vertcat(ca.vec(a), xi)
        nlp = {"x": z, "p": ca.vertcat(x0, goal, cen, half), "f": J, "g": ca.vertcat(*cons)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": tol,
                "ipopt.max_iter": max_iter}
        self._solver = ca.nlpsol("mpc", "ipopt", nlp, opts)
        self._lbg, self._ubg = np.asarray(lbg), np.asarray(ubg)
        self._lbx = np.concatenate([np.full(H * d, -config.a_max), np.zeros(H)])
        self._ubx = np.concatenate([np.full(H * d, config.a_max), np.full(H, np.inf)])
        self._H, self._d = H, d

    def solve(self, x0, subgoal, obstacle_centers, half_sizes, warm_start=None,
              slack_start=None) -> ReferenceResult:
        H, d = self._H, self._d
        a0 = np.zeros((H, 3)) if warm_start is None else np.asarray(warm_start, np.float64)
        xi0 = np.zeros(H) if slack_start is None else np.asarray(slack_start, np.float64)
        z0 = np.concatenate([a0[:, self.axes].ravel(order="F"), xi0])
        par = np.concatenate([np.asarray(x0, np.float64).ravel(), np.asarray(subgoal, np.float64).ravel(),
                              np.asarray(obstacle_centers, np.float64).ravel(),
                              np.asarray(half_sizes, np.float64).ravel()])
        t = time.perf_counter()
        out = self._solver(x0=z0, p=par, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg)
        seconds = time.perf_counter() - t
        stats = self._solver.stats()
        z = np.asarray(out["x"]).ravel()
        a = np.zeros((H, 3))
        a[:, self.axes] = z[: H * d].reshape(d, H).T
        return ReferenceResult(inputs=a, slack=z[H * d:], cost=float(out["f"]),
                               success=bool(stats["success"]), seconds=seconds,
                               iterations=int(stats.get("iter_count", -1)))


def same_side(p_a: np.ndarray, p_b: np.ndarray, centers: np.ndarray, config: MPCConfig) -> bool:
    """Whether two plans (H, 3) pass every obstacle on the same side.

    For each obstacle, at the stage where plan ``b`` comes closest (in keep-out ratio), the signs of
    the offsets to the centre along the axes where either plan is offset by more than 30 % of the
    keep-out size must agree.
    """
    axes = [0, 1] if config.planar else [0, 1, 2]
    for i, shape in enumerate(config.shapes):
        size = np.full(3, config.cube_radius) if shape == "cube" else None
        if size is None:
            size = np.asarray(config.margins[i]) + 0.03  # only a scale for the sign test
        da = (p_a - centers[:, i]) / size
        db = (p_b - centers[:, i]) / size
        k = int(np.argmin(np.max(np.abs(db[:, axes]), axis=1)))
        for ax in axes:
            if max(abs(da[k, ax]), abs(db[k, ax])) > 0.3 and np.sign(da[k, ax]) != np.sign(db[k, ax]):
                return False
    return True


def reference_solutions(scenarios, config: MPCConfig) -> dict:
    """IPOPT on each scenario from the zero initial guess, scored by the JAX cost/violation code.

    Returns per-scenario numpy arrays: ``cost``, ``feasible``, ``seconds``, ``positions`` (n, H, 3).
    """
    import jax
    import jax.numpy as jnp

    from mpchgg_jax.mpc import model, problem

    sc = jax.tree.map(np.asarray, scenarios)
    ref = IpoptReference(config)
    mask = problem.axis_mask(config)

    @jax.jit
    def evaluate(x0, goal, centers, half, a):
        p, v = model.rollout(x0[:3], x0[3:] * mask, a, config.dt)
        xi = problem.required_slack(p, centers, half, config)
        g = jnp.where(mask > 0, goal, x0[:3])
        return (problem.cost(p, v, a, xi, g, config.weights, config),
                problem.exact_violation(p, v, a, centers, half, config), jnp.max(xi), p)

    n = sc.x0.shape[0]
    out = {"cost": np.zeros(n), "seconds": np.zeros(n), "feasible": np.zeros(n, bool),
           "positions": np.zeros((n, config.horizon, 3))}
    for k in range(n):
        r = ref.solve(sc.x0[k], sc.subgoal[k], sc.centers[k], sc.half_sizes[k])
        c, viol, xi, p = evaluate(*(jnp.asarray(x, jnp.float32) for x in
                                    (sc.x0[k], sc.subgoal[k], sc.centers[k], sc.half_sizes[k], r.inputs)))
        out["cost"][k] = float(c)
        out["seconds"][k] = r.seconds
        out["feasible"][k] = r.success and float(xi) <= config.slack_tol and float(viol) <= config.violation_tol
        out["positions"][k] = np.asarray(p)
    return out


def compare(scenarios, solutions, config: MPCConfig, *, reference: dict | None = None,
            cost_floor: float = 1e-2) -> dict:
    """Compare JAX ``solutions`` with IPOPT (:func:`reference_solutions`, computed unless given).

    Returns a dict of per-scenario numpy arrays: ``gap`` (relative cost gap, floor ``cost_floor``),
    ``ipopt_feasible``, ``jax_feasible``, ``same_side``, ``ipopt_seconds``, ``jax_violation``,
    ``jax_max_abs_input``, ``ipopt_cost``, ``jax_cost``.
    """
    import jax

    ref = reference_solutions(scenarios, config) if reference is None else reference
    sc = jax.tree.map(np.asarray, scenarios)
    sol = jax.tree.map(np.asarray, solutions)
    n = sc.x0.shape[0]
    c = ref["cost"]
    return {
        "gap": (sol.cost - c) / np.maximum(np.abs(c), cost_floor),
        "ipopt_cost": c, "ipopt_seconds": ref["seconds"], "ipopt_feasible": ref["feasible"],
        "same_side": np.array([same_side(sol.positions[k], ref["positions"][k], sc.centers[k], config)
                               for k in range(n)]),
        "jax_cost": sol.cost, "jax_feasible": sol.feasible, "jax_violation": sol.max_violation,
        "jax_max_abs_input": np.abs(sol.inputs).max(axis=(1, 2)),
    }


def summarise(stats: dict) -> dict:
    """Headline numbers of :func:`compare`: gaps on pairs both feasible and on the same side."""
    both = stats["ipopt_feasible"] & stats["jax_feasible"]
    pairs = both & stats["same_side"]
    gap = stats["gap"][pairs]
    ipf = stats["ipopt_feasible"]
    return {
        "n": int(len(stats["gap"])),
        "ipopt_feasible_rate": float(ipf.mean()),
        "jax_feasible_rate": float(stats["jax_feasible"].mean()),
        "jax_feasible_given_ipopt_feasible": float(stats["jax_feasible"][ipf].mean()) if ipf.any() else float("nan"),
        "violation_ok_given_ipopt_feasible": (float((stats["jax_violation"][ipf] <= 1e-3).mean()) if ipf.any()
                                              else float("nan")),
        "different_side_rate": float(1.0 - stats["same_side"][both].mean()) if both.any() else float("nan"),
        "gap_median": float(np.median(gap)) if gap.size else float("nan"),
        "gap_p95": float(np.percentile(gap, 95)) if gap.size else float("nan"),
        "gap_max": float(gap.max()) if gap.size else float("nan"),
        "gap_all_median": float(np.median(stats["gap"])),
        "gap_all_p95": float(np.percentile(stats["gap"], 95)),
        "ipopt_ms_median": float(np.median(stats["ipopt_seconds"]) * 1e3),
    }
