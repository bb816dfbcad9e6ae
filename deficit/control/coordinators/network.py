"""A trained muscle-coordination network in the style of MASS (Lee et al. 2019).

Input: the desired joint torques, the torque-per-activation matrix A = G diag(f0 s f_l f_v) (only the
entries a muscle can ever reach: the DoFs of the joints it crosses) and the passive torques, all of
which already carry the strength scales. Output: activations in [0, 1] (sigmoid).
Training is self-supervised: minimize  |A a + τ_p − τ_des|² / τ_scale²  +  w_effort |a|²  over
states along the clip with random strength scales, so the network has seen weakened muscles.
Inference runs in numpy (a few tens of µs).
"""
from __future__ import annotations

import numpy as np

from deficit.control.registry import CoordinatorOutput

TORQUE_SCALE_NM = 100.0  # input/loss normalization of torques


def reachable_pairs(layer) -> np.ndarray:
    """(K, 2) (dof, muscle) pairs with a possibly nonzero moment arm: DoFs of joints between a
    muscle's first and last bodies."""
    spec = layer.spec
    dof_of_joint, k = {}, 0
    for j in spec.actuated_joints:
        dof_of_joint[j.index] = list(range(k, k + j.ndof))
        k += j.ndof
    pairs = []
    for m in range(layer.M):
        links = set(layer.pt_link[layer.pt_start[m]:(layer.pt_start[m + 1] if m + 1 < layer.M else len(layer.pt_link))])
        crossed = set()
        for jj, j in enumerate(layer.joints):
            inside = [layer.sub[jj, b] > 0 for b in links]
            if any(inside) and not all(inside):
                crossed.add(j.index)
        for ji in sorted(crossed):
            pairs += [(d, m) for d in dof_of_joint[ji]]
    return np.array(pairs, dtype=np.int64)


class NetworkCoordinator:
    kind = "network"

    def __init__(self, ndof: int, n_muscles: int, pairs: np.ndarray, hidden: tuple = (256, 256),
                 effort_weight: float = 1e-3, weights: list | None = None):
        self.ndof, self.M = ndof, n_muscles
        self.pairs = np.asarray(pairs, dtype=np.int64)
        self.hidden = tuple(hidden)
        self.effort_weight = effort_weight
        self.n_in = 2 * ndof + len(self.pairs)
        self.weights = weights  # list of (W (out, in), b (out,)) numpy arrays

    @classmethod
    def from_config(cls, character, config: dict, state_dict=None):
        layer = character.muscle_layer()
        pairs = np.asarray(config.get("pairs")) if config.get("pairs") is not None else reachable_pairs(layer)
        net = cls(len(character.spec.dof_names), layer.M, pairs, tuple(config.get("hidden", (256, 256))),
                  float(config.get("effort_weight", 1e-3)))
        if state_dict is not None:
            net.load_state_dict(state_dict)
        return net

    def config(self) -> dict:
        return {"kind": self.kind, "hidden": list(self.hidden), "effort_weight": self.effort_weight,
                "pairs": self.pairs.astype(np.int32), "torque_scale_nm": TORQUE_SCALE_NM}

    def torch_module(self):
        import torch

        layers, n = [], self.n_in
        for h in self.hidden:
            layers += [torch.nn.Linear(n, h), torch.nn.ELU()]
            n = h
        layers += [torch.nn.Linear(n, self.M)]
        return torch.nn.Sequential(*layers)

    def state_dict(self) -> dict:
        return {f"{i}": {"W": W.astype(np.float32), "b": b.astype(np.float32)} for i, (W, b) in enumerate(self.weights)}

    def load_state_dict(self, sd: dict) -> None:
        self.weights = [(np.asarray(sd[k]["W"], dtype=np.float64), np.asarray(sd[k]["b"], dtype=np.float64))
                        for k in sorted(sd, key=int)]

    def set_from_torch(self, module) -> None:
        import torch

        ws = []
        for m in module:
            if isinstance(m, torch.nn.Linear):
                ws.append((m.weight.detach().double().numpy().copy(), m.bias.detach().double().numpy().copy()))
        self.weights = ws

    def features(self, tau_des, G, capacity, passive) -> np.ndarray:
        A = G * capacity[None, :]
        tau_p = G @ passive
        s = 1.0 / TORQUE_SCALE_NM
        return np.concatenate([tau_des * s, tau_p * s, A[self.pairs[:, 0], self.pairs[:, 1]] * s])

    def reset(self) -> None:
        pass

    def solve(self, tau_des, G, capacity, passive, lower=None, upper=None) -> CoordinatorOutput:
        x = self.features(tau_des, G, capacity, passive)
        for i, (W, b) in enumerate(self.weights):
            x = W @ x + b
            if i < len(self.weights) - 1:
                x = np.where(x > 0, x, np.expm1(np.minimum(x, 0)))  # ELU
        a = 1.0 / (1.0 + np.exp(-x))
        if lower is not None:
            a = np.clip(a, lower, upper)
        torque = G @ (capacity * a + passive)
        return CoordinatorOutput(activation=a, torque=torque, iterations=0)
