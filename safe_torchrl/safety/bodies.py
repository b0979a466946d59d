"""Bodies beyond discs: one class per kind of body a drone keeps clear of, each giving its discrete-time rows.

The discrete-time rows (:mod:`safe_torchrl.safety.discrete`) keep each drone's *stopping segment*
S = [p, p + c·v] at a safety distance δ from every body. For a body B and a unit normal n (from the
body towards the drone) they need three numbers per drone and body:

    m = min over S of nᵀq,      M = max over B of nᵀq,      g = m − M − δ,

and ask that the next segment come no nearer along n than m − γ·g (one linear row in the drone's
action). A kind of body is what computes (n, m, M): :meth:`Barrier.separation`.

**Why any n is sound.** The slab {M ≤ nᵀq ≤ m} separates S from B, so dist(S, B) ≥ m − M for *every*
unit n: g ≥ 0 implies dist ≥ δ. The row keeps g(x⁺) ≥ (1 − γ)·g(x) for the n of this step as long as
the body does not move within the step (M unchanged), which is the obstacle case of the discrete
rows' proof (docs/design/safety_layer.md). So a kind is sound as soon as its M is the body's
support in direction n (or an upper bound of it) and its m is S's lowest point along n; the
choice of n only decides how conservative the row is. Each kind here takes n along the segment's
*closest points* to the body, where m − M = dist(S, B): the row is then the exact barrier. Where
the segment touches or crosses the body (an unsafe state), m − M ≤ 0 for every n, so g < 0 and the
shield's diagnostics say so.

**Recursive feasibility** is the obstacle case's too: braking keeps S(x⁺) ⊆ S(x), so m cannot
decrease and every row holds at once with the same action.

Kinds: :class:`Discs` (discs and spheres beside the scene's own obstacles), :class:`HalfSpaces` (world bounds, floor, ceiling, no-fly half-planes), :class:`Boxes`
(axis-aligned or rotated rectangles and boxes), :class:`Polygons` (convex, 2-D), :class:`Segments`
(VMAS ``Line``, capsules with a radius), :class:`Movers` (discs that move by themselves, under
declared speed and acceleration bounds); a user adds a kind by subclassing :class:`ConvexBarrier`
(closest points and support) or :class:`Barrier` (any (n, m, M)), without editing the package.

Every kind's geometry is either fixed (tensors of shape [K, ...], the same in every scene of the
batch) or read per call from the tensordict (a key, whose tensor is [*B, K, ...]).
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from typing import Dict, Mapping, Optional, Sequence, Tuple, Union

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from safe_torchrl.safety._validation import _check_positive
from safe_torchrl.safety.barriers import _dot
from safe_torchrl.safety.discrete import _lowest, _point_segment, _segment_segment, _unit
from safe_torchrl.safety.keys import _is_key

__all__ = ["Barrier", "ConvexBarrier", "Discs", "HalfSpaces", "Boxes", "Polygons", "Segments", "Movers"]

Geometry = Union[torch.Tensor, NestedKey, float, Sequence]


class Barrier(ABC):
    """A kind of body the drones keep clear of (module docstring): its geometry and its (n, m, M).

    Subclasses declare ``fields``: the name of each geometry tensor and how many trailing
    dimensions one body's entry has (a centre [d]: 1; a rotation [d, d]: 2; a radius: 0), and
    implement :meth:`separation`. The constructor of a subclass passes each field's value to
    ``super().__init__``: a tensor (fixed; [K, ...]), a key of the tensordict ([*B, K, ...]), or None
    for an optional field the body does without (a box's rotation, a mover's velocity).

    Attributes:
        radius_field: the field that holds each body's own radius (added to the safety distance), or None.
    """

    #: {field name: trailing dimensions of one body's entry}
    fields: Dict[str, int] = {}
    radius_field: Optional[str] = None

    def __init__(self, **geometry: Geometry) -> None:
        unknown = sorted(set(geometry) - set(self.fields))
        missing = sorted(set(self.fields) - set(geometry))
        if unknown or missing:
            raise ValueError(f"{type(self).__name__}: geometry fields {sorted(self.fields)}; "
                             f"unknown {unknown}, missing {missing}")
        self._geometry: Dict[str, Union[torch.Tensor, NestedKey]] = {}
        for name, value in geometry.items():
            if value is None:  # an optional field this body does without
                continue
            if _is_key(value):
                self._geometry[name] = value
                continue
            # numbers and lists in float64, so that the rows (float64 by default) see them as written
            tensor = torch.as_tensor(value, dtype=torch.float64 if not torch.is_tensor(value) else value.dtype)
            if not tensor.is_floating_point():
                tensor = tensor.to(torch.float64)
            if tensor.dim() == self.fields[name]:  # one body given without its K axis
                tensor = tensor.unsqueeze(0)
            if tensor.dim() != self.fields[name] + 1:
                raise ValueError(f"{type(self).__name__}: fixed {name} must be [K{', ...' * bool(self.fields[name])}] "
                                 f"with {self.fields[name]} dimension(s) per body, got shape {tuple(tensor.shape)}")
            if not bool(torch.isfinite(tensor).all()):
                raise ValueError(f"{type(self).__name__}: {name} contains NaN or inf")
            self._geometry[name] = tensor
        self._check_fixed({k: v for k, v in self._geometry.items() if torch.is_tensor(v)})

    def _check_fixed(self, fixed: Mapping[str, torch.Tensor]) -> None:
        """Checks of the fixed geometry at construction (shapes agree, sizes positive, ...); a subclass's."""

    @property
    def keys(self) -> Tuple[NestedKey, ...]:
        """The tensordict keys this barrier reads per call (none for a fixed body)."""
        return tuple(v for v in self._geometry.values() if not torch.is_tensor(v))

    def geometry(self, tensordict: Optional[TensorDictBase] = None) -> Dict[str, torch.Tensor]:
        """{field: tensor}: the fixed ones, and the keyed ones read from ``tensordict``."""
        out = {}
        for name, value in self._geometry.items():
            if torch.is_tensor(value):
                out[name] = value
            else:
                got = None if tensordict is None else tensordict.get(value, None)
                if got is None:
                    raise KeyError(f"{type(self).__name__} reads its {name} from the key {value!r}, "
                                   f"missing from the tensordict")
                out[name] = got
        return out

    def at_bodies(self, geometry: Mapping[str, torch.Tensor], dtype, device) -> Dict[str, torch.Tensor]:
        """The geometry in ``dtype``, each field shaped to broadcast against [*B, N, K, ...]: a fixed
        [K, ...] as it is, a per-scene [*B, K, ...] with a drones' axis inserted before K."""
        out = {}
        for name, value in geometry.items():
            value = value.to(dtype=dtype, device=device)
            trailing = self.fields[name]
            if value.dim() > trailing + 1:
                value = value.unsqueeze(-(trailing + 2))
            out[name] = value
        return out

    def radius(self, geometry: Mapping[str, torch.Tensor]) -> Union[torch.Tensor, float]:
        """Each body's own radius, broadcastable to [*B, N, K] (0 without a radius field)."""
        return 0.0 if self.radius_field is None else geometry[self.radius_field]

    @abstractmethod
    def separation(self, start: torch.Tensor, reach: torch.Tensor,
                   geometry: Mapping[str, torch.Tensor]) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(n [*B, N, K, d], m [*B, N, K], M [*B, N, K]) for the stopping segments [start, start + reach]
        ([*B, N, 1, d] each) and the bodies (``geometry`` from :meth:`at_bodies`): a unit normal from each
        body towards each drone, the segment's lowest and the body's highest value of nᵀq (module docstring).
        M may bound the body's support from above; n must be unit or zero (a zero n leaves the row to the slack).
        """

    def reach(self, geometry: Mapping[str, torch.Tensor]) -> Union[torch.Tensor, float]:
        """ρ [..., K]: how far each body may move (any direction) within one control period; 0 for a static body.
        The rows of a body that moves keep M + ρ/γ (see :class:`Movers`)."""
        return 0.0

    def distance(self, point: torch.Tensor, geometry: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Each point's signed distance to each body's surface, radius included ([*B, N, d] → [*B, N, K]; < 0 inside):
        what a contact count compares with a drone's radius. ``geometry`` from :meth:`at_bodies`."""
        raise NotImplementedError(f"{type(self).__name__} does not give point distances (only its rows)")

    def __repr__(self) -> str:
        parts = [f"{k}={v!r}" if not torch.is_tensor(v) else f"{k}=[{', '.join(map(str, v.shape))}]"
                 for k, v in self._geometry.items()]
        return f"{type(self).__name__}({', '.join(parts)})"


class ConvexBarrier(Barrier):
    """A convex body given by its closest points to a segment and its support function.

    n = (q_S − q_B)/‖q_S − q_B‖ from the closest points (q_S on the segment, q_B on the body),
    falling back to the direction from the body's :meth:`centre` to the segment's start where they
    meet; m = the segment's lowest nᵀq; M = :meth:`support`. With exact closest points the row is the
    exact barrier dist(S, B) − δ (module docstring).
    """

    @abstractmethod
    def closest(self, start, reach, geometry) -> Tuple[torch.Tensor, torch.Tensor]:
        """(q_S, q_B), each [*B, N, K, d]: closest points of each segment and each body."""

    @abstractmethod
    def support(self, n, geometry) -> torch.Tensor:
        """max over each body of nᵀq, [*B, N, K], for normals n [*B, N, K, d]."""

    @abstractmethod
    def centre(self, geometry) -> torch.Tensor:
        """A point inside each body, broadcastable to [*B, N, K, d] (the fallback normal's origin)."""

    def separation(self, start, reach, geometry):
        q_s, q_b = self.closest(start, reach, geometry)
        n = _unit(q_s - q_b, start - self.centre(geometry))
        return n, _lowest(n, start, reach), self.support(n, geometry)


class Discs(ConvexBarrier):
    """Discs (2-D) or spheres (3-D) of their own radii: more of what the scene's obstacles are, given as a barrier.

    The closest point of a segment to a centre is exact, and the support is nᵀc; the radius joins the
    safety distance. The rows are the built-in obstacle rows' (a test checks that the two agree), so
    this is how to add discs beside the scene's own: fixed ones (a no-fly cylinder), or keyed ones
    read per scene.

    Args:
        centre: [K, d] or a key. radius: ≥ 0 (0 default), a number, [K] or a key.

    Examples:
        >>> import torch
        >>> zone = Discs(centre=[[1.0, 0.0]], radius=0.2)
        >>> geo = zone.at_bodies(zone.geometry(), torch.float64, "cpu")
        >>> n, m, M = zone.separation(torch.zeros(1, 1, 1, 2, dtype=torch.float64),
        ...                           torch.tensor([[[[0.5, 0.0]]]], dtype=torch.float64), geo)
        >>> round(float(m - M), 12)  # the segment ends 0.5 short of the centre (the radius is the safety distance's)
        0.5
    """

    fields = {"centre": 1, "radius": 0}
    radius_field = "radius"

    def __init__(self, centre: Geometry, radius: Geometry = 0.0) -> None:
        super().__init__(centre=centre, radius=radius)

    def _check_fixed(self, fixed):
        if "radius" in fixed and not bool((fixed["radius"] >= 0).all()):
            raise ValueError(f"{type(self).__name__}: every radius must be >= 0")

    def centre(self, geometry):
        return geometry["centre"]

    def closest(self, start, reach, geometry):
        c = geometry["centre"]
        start, reach, c = torch.broadcast_tensors(start, reach, c)
        return _point_segment(start, reach, c), c

    def support(self, n, geometry):
        return _dot(n, geometry["centre"])

    def distance(self, point, geometry):
        return (point.unsqueeze(-2) - geometry["centre"]).norm(dim=-1) - geometry["radius"]


class HalfSpaces(Barrier):
    """Half-spaces the drones stay out of: body k is {q : n_kᵀq ≤ offset_k}, n_k a unit normal pointing
    to the free side (world bounds, a floor, a ceiling, a no-fly half-plane).

    n = n_k, m = the segment's lowest n_kᵀq, M = offset_k: the row keeps every sampled centre at
    least δ = r_d + margin inside the free side (r_d the drone's radius).

    Args:
        normal: [K, d] or a key of [*B, K, d] (non-zero; normalised where used).
        offset: [K] or a key of [*B, K].

    Examples:
        >>> import torch
        >>> no_fly = HalfSpaces(normal=[[-1.0, 0.0]], offset=[-1.5])  # keep x ≤ 1.5 − δ
        >>> start, reach = torch.tensor([[[[1.0, 0.0]]]]), torch.tensor([[[[0.2, 0.0]]]])  # [B, N, 1, d]
        >>> n, m, M = no_fly.separation(start, reach, no_fly.at_bodies(no_fly.geometry(), torch.float32, "cpu"))
        >>> round(float(m - M), 6)  # the segment's far end, x = 1.2, is 0.3 from the plane x = 1.5
        0.3
    """

    fields = {"normal": 1, "offset": 0}

    def __init__(self, normal: Geometry, offset: Geometry) -> None:
        super().__init__(normal=normal, offset=offset)
        if torch.is_tensor(self._geometry["normal"]) and not bool((self._geometry["normal"].norm(dim=-1) > 0).all()):
            raise ValueError("HalfSpaces: every normal must be non-zero")

    def _check_fixed(self, fixed):
        if "normal" in fixed and "offset" in fixed and fixed["normal"].shape[0] != fixed["offset"].shape[0]:
            raise ValueError(f"HalfSpaces: {fixed['normal'].shape[0]} normals and {fixed['offset'].shape[0]} offsets")

    @staticmethod
    def _normal(geometry):
        """The unit normals (keyed normals come as given)."""
        n = geometry["normal"]
        return n / n.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(n.dtype).tiny)

    def separation(self, start, reach, geometry):
        n = self._normal(geometry)
        n = n.expand(torch.broadcast_shapes(start.shape, n.shape))  # [*B, N, K, d]
        return n, _lowest(n, start, reach), geometry["offset"].expand(n.shape[:-1])

    def distance(self, point, geometry):
        return _dot(point.unsqueeze(-2), self._normal(geometry)) - geometry["offset"]


class Boxes(ConvexBarrier):
    """Boxes: 2-D rectangles or 3-D boxes, axis-aligned or rotated, optionally rounded by a radius.

    Body k is {c_k + R_k·x : |x_j| ≤ h_kj} ⊕ ball(radius_k). Its support is nᵀc + Σ_j h_j·|(Rᵀn)_j|.
    The closest points of a segment and a box are exact: in the box's frame, the nearest pair among
    the segment against each of the box's edges (4 in 2-D, 12 in 3-D) and, in 3-D, each end of the
    segment against the box (its clamp). For a segment disjoint from the box the nearest pair either
    has a point on an edge, or an end of the segment, or lies over a face with the segment parallel to
    it, where an end or an edge gives the same distance; so the minimum over these candidates is the
    distance.

    Args:
        centre: [K, d] or a key. half_size: [K, d] (each > 0) or a key.
        rotation: None (axis-aligned), [K, d, d] (columns: the box's axes in the world; orthonormal) or a key;
            in 2-D also [K] angles (rad).
        radius: rounding of every edge (≥ 0; 0 default), a number, [K] or a key.

    Examples:
        >>> import torch
        >>> wall = Boxes(centre=[[1.0, 0.0]], half_size=[[0.1, 0.5]])
        >>> geo = wall.at_bodies(wall.geometry(), torch.float64, "cpu")
        >>> n, m, M = wall.separation(torch.zeros(1, 1, 1, 2, dtype=torch.float64),
        ...                           torch.tensor([[[[0.5, 0.0]]]], dtype=torch.float64), geo)
        >>> n.tolist(), round(float(m - M), 12)  # the segment ends 0.4 short of the face x = 0.9
        ([[[[-1.0, 0.0]]]], 0.4)
    """

    fields = {"centre": 1, "half_size": 1, "rotation": 2, "radius": 0}
    radius_field = "radius"

    def __init__(self, centre: Geometry, half_size: Geometry, rotation: Optional[Geometry] = None,
                 radius: Geometry = 0.0) -> None:
        if rotation is not None and not _is_key(rotation):
            rotation = torch.as_tensor(rotation, dtype=torch.float64 if not torch.is_tensor(rotation) else rotation.dtype)
            if rotation.dim() <= 1:  # 2-D angles
                angle = rotation.reshape(-1)
                cos, sin = angle.cos(), angle.sin()
                rotation = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)
        super().__init__(centre=centre, half_size=half_size, rotation=rotation, radius=radius)

    def _check_fixed(self, fixed):
        if "half_size" in fixed and not bool((fixed["half_size"] > 0).all()):
            raise ValueError("Boxes: every half_size must be > 0")
        if "radius" in fixed and not bool((fixed["radius"] >= 0).all()):
            raise ValueError("Boxes: every radius must be >= 0")
        if "centre" in fixed and "half_size" in fixed and fixed["centre"].shape != fixed["half_size"].shape:
            raise ValueError(f"Boxes: centre {tuple(fixed['centre'].shape)} and half_size "
                             f"{tuple(fixed['half_size'].shape)} must share the shape [K, d]")
        if "rotation" in fixed:
            R = fixed["rotation"]
            eye = torch.eye(R.shape[-1], dtype=R.dtype)
            if R.shape[-1] != R.shape[-2] or not torch.allclose(R.transpose(-1, -2) @ R, eye.expand_as(R), atol=1e-5):
                raise ValueError("Boxes: every rotation must be an orthonormal [d, d] matrix")
        if "centre" in fixed and fixed["centre"].shape[-1] not in (2, 3):
            raise ValueError(f"Boxes: centres must be 2-D or 3-D, got d={fixed['centre'].shape[-1]}")

    def _local(self, x, geometry):
        """World vectors x [..., K, d] in each box's frame (Rᵀx; x itself for an axis-aligned box)."""
        if "rotation" not in geometry:
            return x
        R = geometry["rotation"]
        return (R.transpose(-1, -2) @ x.unsqueeze(-1)).squeeze(-1)

    def _world(self, x, geometry):
        if "rotation" not in geometry:
            return x
        return (geometry["rotation"] @ x.unsqueeze(-1)).squeeze(-1)

    def centre(self, geometry):
        return geometry["centre"]

    def closest(self, start, reach, geometry):
        c, h = geometry["centre"], geometry["half_size"]
        p = self._local(start - c, geometry)
        D = self._local(reach.expand_as(p), geometry)
        h = h.expand_as(p)
        d = p.shape[-1]
        best_s = best_b = best = None
        for q_s, q_b in self._candidates(p, D, h, d):
            dist = _dot(q_s - q_b, q_s - q_b)
            if best is None:
                best, best_s, best_b = dist, q_s, q_b
            else:
                nearer = (dist < best).unsqueeze(-1)
                best = torch.minimum(best, dist)
                best_s, best_b = torch.where(nearer, q_s, best_s), torch.where(nearer, q_b, best_b)
        return self._world(best_s, geometry) + c, self._world(best_b, geometry) + c

    @staticmethod
    def _candidates(p, D, h, d):
        """(q_S, q_B) pairs in the box frame whose nearest is the closest pair (class docstring)."""
        signs = list(itertools.product((-1.0, 1.0), repeat=d))
        for axis in range(d):  # edges along `axis`: the other coordinates at ± their half sizes
            for corner in signs:
                if corner[axis] != -1.0:
                    continue
                a = h * h.new_tensor(corner)
                edge = torch.zeros_like(h)
                edge[..., axis] = 2 * h[..., axis]
                yield _segment_segment(p, D, a, edge)
        if d == 3:
            for end in (p, p + D):
                yield end, torch.maximum(torch.minimum(end, h), -h)

    def support(self, n, geometry):
        local = self._local(n, geometry)
        return _dot(n, geometry["centre"]) + _dot(local.abs(), geometry["half_size"])

    def distance(self, point, geometry):
        q = self._local(point.unsqueeze(-2) - geometry["centre"], geometry)
        excess = q.abs() - geometry["half_size"]
        outside = excess.clamp_min(0).norm(dim=-1)
        return torch.where(outside > 0, outside, excess.amax(-1)) - geometry["radius"]


class Polygons(ConvexBarrier):
    """Convex polygons in 2-D, each given by its V vertices in order (either orientation), optionally rounded.

    The support is the largest nᵀv over the vertices; the closest points are the nearest pair of the
    segment against each edge, exact for a segment disjoint from the polygon (the polygon's nearest
    point lies on its boundary, the union of its edges).

    Args:
        vertices: [K, V, 2] (V ≥ 3, convex) or a key of [*B, K, V, 2].
        radius: rounding (≥ 0), a number, [K] or a key.

    Examples:
        >>> import torch
        >>> tri = Polygons(vertices=[[[1.0, -1.0], [2.0, 0.0], [1.0, 1.0]]])
        >>> geo = tri.at_bodies(tri.geometry(), torch.float64, "cpu")
        >>> n, m, M = tri.separation(torch.zeros(1, 1, 1, 2, dtype=torch.float64),
        ...                          torch.tensor([[[[0.5, 0.0]]]], dtype=torch.float64), geo)
        >>> round(float(m - M), 12)  # from x = 0.5 to the edge x = 1
        0.5
    """

    fields = {"vertices": 2, "radius": 0}
    radius_field = "radius"

    def __init__(self, vertices: Geometry, radius: Geometry = 0.0) -> None:
        super().__init__(vertices=vertices, radius=radius)

    def _check_fixed(self, fixed):
        if "vertices" not in fixed:
            return
        v = fixed["vertices"]
        if v.shape[-1] != 2 or v.shape[-2] < 3:
            raise ValueError(f"Polygons: vertices must be [K, V >= 3, 2], got {tuple(v.shape)}")
        edge = v.roll(-1, -2) - v
        turn = edge[..., 0] * edge.roll(-1, -2)[..., 1] - edge[..., 1] * edge.roll(-1, -2)[..., 0]
        convex = (turn >= -1e-12).all(-1) | (turn <= 1e-12).all(-1)
        if not bool(convex.all()) or not bool((turn.abs().amax(-1) > 0).all()):
            raise ValueError("Polygons: every polygon must be convex and non-degenerate, its vertices in order")
        if "radius" in fixed and not bool((fixed["radius"] >= 0).all()):
            raise ValueError("Polygons: every radius must be >= 0")

    def centre(self, geometry):
        return geometry["vertices"].mean(-2)

    def closest(self, start, reach, geometry):
        v = geometry["vertices"]  # [..., K, V, 2]
        edges = v.roll(-1, -2) - v
        p = start.unsqueeze(-2)  # against the V edges at once
        D = reach.unsqueeze(-2)
        q_s, q_b = _segment_segment(*torch.broadcast_tensors(p, D, v, edges))
        dist = _dot(q_s - q_b, q_s - q_b)
        nearest = dist.argmin(-1, keepdim=True).unsqueeze(-1).expand(*dist.shape[:-1], 1, 2)
        return q_s.gather(-2, nearest).squeeze(-2), q_b.gather(-2, nearest).squeeze(-2)

    def support(self, n, geometry):
        v = geometry["vertices"]
        return (n.unsqueeze(-2) * v).sum(-1).amax(-1)

    def distance(self, point, geometry):
        v = geometry["vertices"]
        edges = v.roll(-1, -2) - v
        q = point.unsqueeze(-2).unsqueeze(-2)  # [*B, N, 1, 1, 2] against [..., K, V, 2]
        to_edge = (q - _point_segment(v, edges, q)).norm(dim=-1).amin(-1)
        w = q - v
        cross = edges[..., 0] * w[..., 1] - edges[..., 1] * w[..., 0]
        inside = (cross >= 0).all(-1) | (cross <= 0).all(-1)
        return torch.where(inside, -to_edge, to_edge) - geometry["radius"]


class Segments(ConvexBarrier):
    """Segments [a_k, b_k] (VMAS ``Line`` landmarks), optionally capsules of a radius.

    The closest points are the segment-segment ones (exact); the support is max(nᵀa, nᵀb).

    Args:
        start, end: [K, d] or keys. radius: ≥ 0 (0 default), a number, [K] or a key.

    Examples:
        >>> import torch
        >>> line = Segments(start=[[1.0, -1.0]], end=[[1.0, 1.0]])
        >>> geo = line.at_bodies(line.geometry(), torch.float64, "cpu")
        >>> n, m, M = line.separation(torch.zeros(1, 1, 1, 2, dtype=torch.float64),
        ...                           torch.tensor([[[[0.25, 0.0]]]], dtype=torch.float64), geo)
        >>> round(float(m - M), 12)
        0.75
    """

    fields = {"start": 1, "end": 1, "radius": 0}
    radius_field = "radius"

    def __init__(self, start: Geometry, end: Geometry, radius: Geometry = 0.0) -> None:
        super().__init__(start=start, end=end, radius=radius)

    def _check_fixed(self, fixed):
        if "start" in fixed and "end" in fixed and fixed["start"].shape != fixed["end"].shape:
            raise ValueError(f"Segments: start {tuple(fixed['start'].shape)} and end {tuple(fixed['end'].shape)} "
                             f"must share the shape [K, d]")
        if "radius" in fixed and not bool((fixed["radius"] >= 0).all()):
            raise ValueError("Segments: every radius must be >= 0")

    def centre(self, geometry):
        return 0.5 * (geometry["start"] + geometry["end"])

    def closest(self, start, reach, geometry):
        a, b = geometry["start"], geometry["end"]
        return _segment_segment(*torch.broadcast_tensors(start, reach, a, b - a))

    def support(self, n, geometry):
        return torch.maximum(_dot(n, geometry["start"]), _dot(n, geometry["end"]))

    def distance(self, point, geometry):
        a, q = geometry["start"], point.unsqueeze(-2)
        return (q - _point_segment(a, geometry["end"] - a, q)).norm(dim=-1) - geometry["radius"]


class Movers(Discs):
    """Discs that move by themselves (a scripted agent, a target, a vehicle), under declared bounds.

    A :class:`Discs` body (the same closest points, support and distance) that moves: mover k is a disc of
    radius R_k at o_k with velocity w_k that nothing shields: within one control period
    dt it may move anywhere within ρ_k = min(‖w_k‖·dt + ½·a_max·dt², w_max·dt) of o_k (``max_speed`` w_max,
    ``max_acceleration`` a_max: bounds the user declares). With h = m − nᵀo_k − δ the drone's separation
    along n (n along the closest points of its stopping segment and o_k), the next sample has
    h⁺ ≥ m⁺ − nᵀo_k − ρ_k − δ wherever the mover went, so the row m⁺ ≥ m − γ·h + ρ_k keeps
    h⁺ ≥ (1 − γ)·h: the layer's row with M = nᵀo_k + ρ_k/γ (:meth:`reach`; γ the rows' decay). The drones
    keep an extra ρ/γ from a mover, and in the "no nearer" band of the guards h⁺ ≥ h − ρ ≥ ρ/γ − ρ > 0.
    So no sampled position comes within δ of a mover that keeps its bounds, on every certified step. Unlike a
    static body, a mover can close in faster than a drone can get away, so a safe action need not exist at
    every step: where none does, the slack says so on the drone it presses.

    Args:
        centre: [K, d] or a key of [*B, K, d]. radius: ≥ 0, a number, [K] or a key.
        max_speed: w_max > 0 (the bound the mover keeps). dt: the control period (s) of the shield's step.
        velocity: the movers' velocities (a key or [K, d]), or None: then ρ = w_max·dt.
        max_acceleration: a_max ≥ 0 or None (only w_max then bounds the step).

    Raises:
        ValueError: no ``max_speed`` (a mover without a bound cannot be kept clear of), a bound that is not
            finite and positive, or a negative fixed radius.

    Examples:
        >>> import torch
        >>> target = Movers(centre=[[1.0, 0.0]], radius=0.05, max_speed=0.08, dt=0.5)
        >>> geo = target.at_bodies(target.geometry(), torch.float64, "cpu")
        >>> n, m, M = target.separation(torch.zeros(1, 1, 1, 2, dtype=torch.float64),
        ...                             torch.zeros(1, 1, 1, 2, dtype=torch.float64), geo)
        >>> round(float(m - M), 6), float(target.reach(geo))  # 1 km away; the rows keep ρ/γ more
        (1.0, 0.04)
    """

    fields = {"centre": 1, "radius": 0, "velocity": 1}
    radius_field = "radius"

    def __init__(self, centre: Geometry, radius: Geometry = 0.0, *, max_speed: Optional[float] = None,
                 dt: Optional[float] = None, velocity: Optional[Geometry] = None,
                 max_acceleration: Optional[float] = None) -> None:
        if max_speed is None:
            raise ValueError("Movers: declare max_speed, the bound the movers keep: nothing can be kept clear of a "
                             "body that may move arbitrarily fast")
        _check_positive("Movers", "max_speed", max_speed)
        _check_positive("Movers", "dt", dt)
        _check_positive("Movers", "max_acceleration", max_acceleration, optional=True, strict=False)
        self.max_speed, self.dt = float(max_speed), float(dt)
        self.max_acceleration = None if max_acceleration is None else float(max_acceleration)
        Barrier.__init__(self, centre=centre, radius=radius, velocity=velocity)

    def reach(self, geometry) -> torch.Tensor:
        """ρ [..., K]: how far each mover can get in one step."""
        bound = self.max_speed * self.dt
        if "velocity" not in geometry or self.max_acceleration is None:
            return torch.full_like(geometry["centre"][..., 0], bound)
        speed = geometry["velocity"].norm(dim=-1)
        return (speed * self.dt + 0.5 * self.max_acceleration * self.dt ** 2).clamp(max=bound).expand_as(
            geometry["centre"][..., 0])
