"""Wulff shapes: the convex sets whose support functions are the class-pair surface costs.

phi(n) = max_{p in W} <p, n> is a direction-dependent area cost (n points from the first class of
the pair into the second). Two parametric families cover the urban priors: a ball c + B(r)
(isotropic, shifted for "which side is up") and a vertical cylinder c + {|q_xy| <= a, |q_z| <= b}
(a > b favours horizontal interfaces, a < b vertical ones). The solver only needs, per family,
the projection onto W, phi, and the gauge (to scale dual iterates back into W for the dual bound);
all three are vectorised over elements and over pairs of the same family.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Sequence, Tuple

import numpy as np
import torch

from ..errors import InputError


@dataclass(frozen=True)
class WulffShape:
    """``kind`` 'ball' (radius ``a``) or 'cylinder' (horizontal radius ``a``, half height ``b``), centre ``c``."""
    kind: str
    a: float
    b: float = 0.0
    c: Tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if self.kind not in ("ball", "cylinder"):
            raise InputError(f"Wulff shape kind must be 'ball' or 'cylinder', got '{self.kind}'")
        cx, cy, cz = self.c
        inside = ((cx * cx + cy * cy + cz * cz) ** 0.5 < self.a if self.kind == "ball"
                  else (cx * cx + cy * cy) ** 0.5 < self.a and abs(cz) < self.b)
        if not inside:
            raise InputError(f"Wulff shape {self} must contain the origin strictly (costs must stay positive)")

    def flipped(self) -> "WulffShape":
        """The shape of the reversed pair: phi_ji(n) = phi_ij(-n), i.e. W_ji = -W_ij."""
        return WulffShape(self.kind, self.a, self.b, tuple(-v for v in self.c))

    def scaled(self, s: float) -> "WulffShape":
        return WulffShape(self.kind, self.a * s, self.b * s, tuple(v * s for v in self.c))

    def support(self, n: np.ndarray) -> np.ndarray:
        """phi(n) = max_{p in W} <p, n> for directions n (N, 3) (numpy, for per-face use outside the solver)."""
        n = np.asarray(n, np.float64)
        lin = n @ np.asarray(self.c, np.float64)
        if self.kind == "ball":
            return self.a * np.linalg.norm(n, axis=1) + lin
        return self.a * np.linalg.norm(n[:, :2], axis=1) + self.b * np.abs(n[:, 2]) + lin


def ball(r: float, c=(0.0, 0.0, 0.0)) -> WulffShape:
    return WulffShape("ball", r, 0.0, tuple(c))


def cylinder(a: float, b: float, c=(0.0, 0.0, 0.0)) -> WulffShape:
    return WulffShape("cylinder", a, b, tuple(c))


# Urban defaults, keyed (from, to): the normal points from the first class into the second.
URBAN_PRIORS: Dict[Tuple[str, str], WulffShape] = {
    ("ground", "free"): cylinder(1.0, 0.3, (0, 0, -0.25)),      # flat, facing up
    ("building", "free"): cylinder(0.3, 1.0),                  # vertical walls
    ("roof", "free"): ball(0.6, (0, 0, -0.3)),                 # facing up
    ("ground", "building"): cylinder(1.0, 0.3, (0, 0, -0.25)),  # building stands on the ground
    ("building", "roof"): ball(0.5, (0, 0, -0.2)),             # roof above the walls
    ("ground", "roof"): ball(2.0),                            # discouraged
    ("vegetation", "free"): ball(0.5),
    ("ground", "vegetation"): ball(0.5),
    ("building", "vegetation"): ball(0.5),
    ("roof", "vegetation"): ball(0.5),
}
DEFAULT_SHAPE = ball(1.0)


def pair_shapes(labels: Sequence[str], priors: Dict[Tuple[str, str], WulffShape], strength: float
                ) -> List[WulffShape]:
    """Shapes for the stored pairs (i < j) in order, normal from label i into label j.

    phi(n) = <c, n> + a |n_xy| + b |n_z| for a cylinder, so a centre ``c = -c0 e_z`` for
    (ground, free) makes the upward normal cheap: phi(e_z) = b - c0 < phi(-e_z) = b + c0.
    """
    out = []
    n = len(labels)
    for i in range(n):
        for j in range(i + 1, n):
            a, b = labels[i], labels[j]
            if (a, b) in priors:
                shape = priors[(a, b)]
            elif (b, a) in priors:
                shape = priors[(b, a)].flipped()
            else:
                shape = DEFAULT_SHAPE
            out.append(shape.scaled(strength))
    return out


def free_interface_shapes(labels: Sequence[str], priors: Dict[Tuple[str, str], WulffShape]) -> List[WulffShape]:
    """Unit-strength shape of (class, free) for every occupied class, normal from the class into free space:
    W^{c,free} = -W^{free,c} of the stored pair (0, c)."""
    shapes = pair_shapes(labels, priors, 1.0)
    return [shapes[c - 1].flipped() for c in range(1, len(labels))]


def _contains_sum(outer: WulffShape, parts: Sequence[WulffShape]) -> bool:
    """Whether outer contains the Minkowski sum of ``parts`` (exact for balls and cylinders).

    The sum of balls r_k and cylinders (a_k, b_k) centred at sum c_k is a ball of radius sum r_k added
    to a cylinder (sum a_k, sum b_k); d = its centre minus outer's. A cylinder holds it iff the
    horizontal and vertical extents fit: |d_xy| + sum r + sum a <= A, |d_z| + sum r + sum b <= B. A
    ball holds it iff its farthest point fits: sum r + sqrt((|d_xy| + sum a)^2 + (|d_z| + sum b)^2) <= R."""
    r = sum(p.a for p in parts if p.kind == "ball")
    a = sum(p.a for p in parts if p.kind == "cylinder")
    b = sum(p.b for p in parts if p.kind == "cylinder")
    d = [sum(p.c[k] for p in parts) - outer.c[k] for k in range(3)]
    dxy, dz = (d[0] ** 2 + d[1] ** 2) ** 0.5, abs(d[2])
    tol = 1e-9
    if outer.kind == "cylinder":
        return dxy + r + a <= outer.a + tol and dz + r + b <= outer.b + tol
    return r + ((dxy + a) ** 2 + (dz + b) ** 2) ** 0.5 <= outer.a + tol


def redundant_pairs(shapes: Sequence[WulffShape], n_labels: int) -> List[int]:
    """Ids of stored pairs (i < j) whose constraint lambda^j - lambda^i in W^ij the metric model implies.

    If W^ij contains W^ik + W^kj for a label k whose pairs with i and j are kept, then
    phi^ij >= phi^ik + phi^kj in every direction: the metric relaxation already routes every i|j
    interface through an infinitely thin k layer, so dropping pair ij changes no energy and saves
    its jump unknowns (with the urban defaults: ground|roof via building). Only valid for the metric
    solver; the non-metric one must keep every pair."""
    pairs = [(i, j) for i in range(n_labels) for j in range(i + 1, n_labels)]
    pid = {pq: k for k, pq in enumerate(pairs)}

    def shape(i, j):        # W^ij for any order: W^ji = -W^ij
        return shapes[pid[(i, j)]] if i < j else shapes[pid[(j, i)]].flipped()

    dropped: List[int] = []
    for k, (i, j) in enumerate(pairs):
        for m in range(n_labels):
            if m in (i, j):
                continue
            route = (pid[tuple(sorted((i, m)))], pid[tuple(sorted((m, j)))])
            if any(r in dropped for r in route):
                continue
            if _contains_sum(shapes[k], [shape(i, m), shape(m, j)]):
                dropped.append(k)
                break
    return dropped


class ShapeBank:
    """The pair shapes as tensors, grouped by family so every operation is one batched call.

    ``skip``: stored pair ids left out (see :func:`redundant_pairs`). Dual and jump fields are laid
    out (P, 3, E) (component-major, so the per-vector reductions are
    adds of contiguous rows) with the pairs reordered by family (``order``
    lists the stored pair ids in bank order), so each family is a contiguous slice, updated in place.
    """

    def __init__(self, shapes: Sequence[WulffShape], device, dtype=torch.float32, skip: Sequence[int] = ()):
        kinds = ("ball", "cylinder")
        self.order = [k for kind in kinds for k, s in enumerate(shapes) if s.kind == kind and k not in skip]
        self.groups = []
        start = 0
        for kind in kinds:
            members = [shapes[k] for k in self.order if shapes[k].kind == kind]
            if not members:
                continue
            t = lambda v: torch.tensor(v, device=device, dtype=dtype)
            stop = start + len(members)
            self.groups.append((kind, slice(start, stop), t([m.a for m in members])[:, None, None],
                                t([m.b for m in members])[:, None], t([m.c for m in members])[:, :, None]))
            start = stop
        self._centre_axes = [[k for k in range(3) if bool(group[4][:, k].any())] for group in self.groups]

    def project_(self, q: torch.Tensor) -> None:
        """Project q (P, 3, E) onto the pair shapes, in place."""
        for kind, sl, a, b, c in self.groups:
            d = q[sl]
            d.sub_(c)
            if kind == "ball":
                d.mul_(torch.clamp(a * torch.rsqrt((d * d).sum(1, keepdim=True).clamp_min(1e-24)), max=1.0))
            else:
                xy = d[:, :2]
                xy.mul_(torch.clamp(a * torch.rsqrt((xy * xy).sum(1, keepdim=True).clamp_min(1e-24)), max=1.0))
                d[:, 2].clamp_(-b, b)
            d.add_(c)

    def prox_(self, q: torch.Tensor, t: float) -> None:
        """q <- prox_{t phi}(q) = q - t Pi_W(q / t) = q - Pi_{tW}(q) (Moreau), in place: with d = q - t c,
        the ball's residual is d (1 - t a / |d|)_+, the cylinder's that on d_xy and d_z minus d_z
        clamped to +-t b. One pass fewer than projecting a copy, and no copy."""
        for (kind, sl, a, b, c), axes in zip(self.groups, self._centre_axes):
            d = q[sl]
            for k in axes:
                d[:, k].sub_(c[:, k], alpha=t)
            part = d if kind == "ball" else d[:, :2]
            # rsqrt(0) = inf gives the factor 0, right for d = 0
            part.mul_(_squared_norm(part).rsqrt_().mul_(-t * a[:, 0]).add_(1).clamp_(min=0)[:, None])
            if kind == "cylinder":
                dz = d[:, 2]
                dz.sub_(torch.clamp(dz, -t * b, t * b))

    def _centre_dot(self, v, c, axes):
        """<v, c> per pair and element, over the axes where some centre is off zero."""
        out = torch.zeros(v.shape[0], v.shape[2], device=v.device, dtype=v.dtype)
        for k in axes:
            out.addcmul_(v[:, k], c[:, k])
        return out

    def support(self, y: torch.Tensor) -> torch.Tensor:
        """phi(y) summed over pairs: (P, 3, E) -> (E,)."""
        total = torch.zeros(y.shape[2], device=y.device, dtype=y.dtype)
        for (kind, sl, a, b, c), axes in zip(self.groups, self._centre_axes):
            v = y[sl]
            cost = self._centre_dot(v, c, axes)
            if kind == "ball":
                cost.addcmul_(_squared_norm(v).sqrt_(), a[:, 0])
            else:
                cost.addcmul_(_squared_norm(v[:, :2]).sqrt_(), a[:, 0]).addcmul_(v[:, 2].abs(), b)
            total += cost.sum(0)
        return total

    def gauge(self, q: torch.Tensor) -> torch.Tensor:
        """max over pairs of the gauge of q (P, 3, E): q / gauge lies on the boundary of W."""
        out = torch.zeros(q.shape[2], device=q.device, dtype=q.dtype)
        for (kind, sl, a, b, c), axes in zip(self.groups, self._centre_axes):
            v = q[sl]
            if kind == "ball":
                g = self._disc_gauge(v, c, a[:, 0], axes)
            else:
                g = self._disc_gauge(v[:, :2], c[:, :2], a[:, 0], [k for k in axes if k < 2])
                # b +- c_z > 0, so the larger of the two quotients is the one of v_z's sign
                vz = v[:, 2]
                g = torch.maximum(g, torch.maximum(vz / (b + c[:, 2]), vz / (c[:, 2] - b)))
            out = torch.maximum(out, g.amax(0))
        return out

    def _disc_gauge(self, v, c, r, axes):
        """Smallest t >= 0 with |v - t c| <= t r (origin strictly inside c + B(r)); r (P, 1)."""
        k = r * r - (c * c).sum(1)
        vc = self._centre_dot(v, c, axes)
        root = torch.mul(vc, vc).addcmul_(_squared_norm(v), k).sqrt_()
        return root.sub_(vc).div_(k)


def _squared_norm(v):
    """|v|^2 over dim 1 as row products: torch's norm over the middle axis is several times slower on CPU."""
    out = torch.mul(v[:, 0], v[:, 0])
    for k in range(1, v.shape[1]):
        out.addcmul_(v[:, k], v[:, k])
    return out
