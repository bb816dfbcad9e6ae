"""Muscle coordinators: desired joint torques -> muscle activations.

The torque a muscle set produces is affine in the activations a ∈ [0, 1]^M:
    τ(a) = A a + τ_p,   A = G diag(c),  τ_p = G f_p
with G (ndof, M) the moment arms (-dl/dq), c = f0 s f_l f_v the force per unit activation and f_p
the passive force; both already carry the strength scales s, which is how a weakened muscle
shows up to a coordinator.

`StaticOptimization` solves   min_a ½‖A a − (τ_des − τ_p)‖² + ½ ε ‖a‖²   s.t. 0 ≤ a ≤ 1
exactly with Bertsekas' projected Newton method: the Newton direction on the free variables uses
the Woodbury identity, so each iteration costs one ndof×ndof solve however many muscles there are;
warm-started from the previous call it typically converges in a few iterations.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class CoordinatorOutput:
    activation: np.ndarray  # (M,) in [0, 1]
    torque: np.ndarray  # (ndof,) realized torque A a + τ_p
    iterations: int = 0


class StaticOptimization:
    """Exact bounded least squares with an activation-effort term (reference coordinator)."""

    kind = "static_optimization"

    def __init__(self, ndof: int, n_muscles: int, effort_weight: float = 1e-3, tol: float = 1e-8,
                 max_iter: int = 50, dof_weights: np.ndarray | None = None):
        self.ndof, self.M = ndof, n_muscles
        self.eps = float(effort_weight)
        self.tol = tol
        self.max_iter = max_iter
        self.w = np.ones(ndof) if dof_weights is None else np.asarray(dof_weights, dtype=float)
        self.a: np.ndarray | None = None

    def reset(self) -> None:
        self.a = None

    def config(self) -> dict:
        return {"kind": self.kind, "effort_weight": self.eps, "tol": self.tol, "max_iter": self.max_iter}

    def solve(self, tau_des: np.ndarray, G: np.ndarray, capacity: np.ndarray, passive: np.ndarray) -> CoordinatorOutput:
        """Activations realizing tau_des (ndof,) as closely as the muscles allow (and least effort)."""
        sw = np.sqrt(self.w)
        A = (G * capacity[None, :]) * sw[:, None]
        tau_p = G @ passive
        b = (tau_des - tau_p) * sw
        eps = self.eps
        a = self.a if self.a is not None and self.a.shape == (self.M,) else np.zeros(self.M)
        r = A @ a - b
        f = 0.5 * (r @ r) + 0.5 * eps * (a @ a)
        hdiag = np.einsum("ij,ij->j", A, A) + eps
        it = 0
        for it in range(1, self.max_iter + 1):
            g = A.T @ r + eps * a
            # projected-gradient optimality measure
            pg = np.where(a <= 0.0, np.minimum(g, 0.0), np.where(a >= 1.0, np.maximum(g, 0.0), g))
            if np.abs(pg).max() < self.tol * (1.0 + np.abs(b).max()):
                break
            delta = min(1e-3, float(np.abs(pg).max()))
            active = ((a <= delta) & (g > 0.0)) | ((a >= 1.0 - delta) & (g < 0.0))
            free = ~active
            d = np.empty(self.M)
            d[active] = -g[active] / hdiag[active]
            Af = A[:, free]
            gf = g[free]
            # (Af^T Af + eps I)^-1 gf = (gf - Af^T (eps I + Af Af^T)^-1 Af gf) / eps
            K = Af @ Af.T
            K[np.diag_indices_from(K)] += eps
            d[free] = -(gf - Af.T @ np.linalg.solve(K, Af @ gf)) / eps
            t = 1.0
            while True:
                a_new = np.clip(a + t * d, 0.0, 1.0)
                r_new = A @ a_new - b
                f_new = 0.5 * (r_new @ r_new) + 0.5 * eps * (a_new @ a_new)
                if f_new <= f + 1e-4 * (g @ (a_new - a)) or t < 1e-8:
                    break
                t *= 0.5
            a, r, f = a_new, r_new, f_new
        self.a = a
        return CoordinatorOutput(activation=a, torque=(A @ a) / sw + tau_p, iterations=it)
