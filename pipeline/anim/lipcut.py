"""Topological cut of the simulation surface along the lip line (pure functions, mm).

The reconstruction closes the mouth: the upper and the lower lip are one surface. For the mouth to open
they must be separate tissue, so before the skin is built the mesh is cut along the lip line:
:func:`lip_chain` finds the chain of mesh edges from the right mouth corner through the stomion to the
left mouth corner, and :func:`cut_chain` duplicates the chain's interior vertices (not the two
corners) and gives the triangles below the chain the copies. No triangle then joins the two lips, so
no tissue element or spring straddles the slit. :func:`side_of_slit` classifies points (simulation
vertices, render vertices) as above or below the slit by the chain polyline.

Coordinates: the chain is found in the face-local frame (pipeline.anim.face_frame: x towards the
subject's left, y up, z out of the face), so "below" is -y and the chain runs along +x. Faces are
counter-clockwise seen from outside (+z), so a triangle holding the directed chain edge
right→left (c_i → c_i+1) lies above the chain, one holding c_i+1 → c_i below.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import dijkstra

from pipeline.anim.errors import AnimationError

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
I8 = NDArray[np.int8]

GUIDE_MM = 2.0           # the chain's edge cost grows as (1 + (d / GUIDE_MM)²) with distance d from the guide
CORNER_MARGIN_MM = 1.0   # points within this of a corner's x are beside the mouth, not above or below it


@dataclass(frozen=True)
class LipCut:
    """A mesh cut along the lip line.

    vertices (nv + k, 3) mm: the input vertices, then the k lower copies of the chain's interior
    vertices (same positions); faces (M, 3): the input triangles in the input order and winding, those
    below the chain renumbered to the copies; chain (k + 2,): input vertices right corner → left
    corner; side (M,) int8: +1 triangle touching an interior chain vertex from above, -1 from below,
    0 elsewhere."""

    vertices: F64
    faces: I64
    chain: I64
    side: I8

    @property
    def n_uncut(self) -> int:
        """Vertices of the input mesh."""
        return len(self.vertices) - (len(self.chain) - 2)

    @property
    def source(self) -> I64:
        """(nv + k,) input vertex each vertex is or copies."""
        out: I64 = np.r_[np.arange(self.n_uncut), self.chain[1:-1]].astype(np.int64)
        return out

    @property
    def is_copy(self) -> NDArray[np.bool_]:
        """(nv + k,) the vertex is a lower copy (below the slit)."""
        return np.arange(len(self.vertices)) >= self.n_uncut

    def carry_map(self, m: I64) -> I64:
        """A vertex map of the input mesh (nv,) -> input vertex (e.g. the mirror image) carried to the
        cut mesh (nv + k,): a copy maps to the copy of its source's image (itself when the image is a
        corner or off the chain)."""
        copy_of = np.arange(self.n_uncut, dtype=np.int64)
        copy_of[self.chain[1:-1]] = np.arange(self.n_uncut, len(self.vertices))
        m = np.asarray(m, dtype=np.int64)
        out: I64 = np.r_[m, copy_of[m[self.chain[1:-1]]]]
        return out


def _edges(faces: I64) -> I64:
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    out: I64 = np.unique(e, axis=0)
    return out


def _distance_to_polyline(p: F64, line: F64) -> F64:
    """Distance (N,) mm of 2-D points p (N, 2) to the polyline line (K, 2)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(((p[:, None, :] - a[None]) * ab[None]).sum(2) / np.maximum((ab * ab).sum(1), 1e-12), 0.0, 1.0)
    d = p[:, None, :] - (a[None] + t[:, :, None] * ab[None])
    out: F64 = np.sqrt((d * d).sum(2)).min(1)
    return out


def lip_chain(local: F64, faces: I64, right: F64, stomion: F64, left: F64,
              border: NDArray[np.bool_]) -> I64:
    """The chain of mesh edges (vertex indices, right corner first) along the lip line.

    local (nv, 3): vertices in the face-local frame, mm; faces (M, 3); right, stomion, left (3,):
    mouth corners and stomion (midpoint of the lip landmarks) in that frame; border (nv,): vertices on
    the open mesh border, which the chain avoids. The chain follows the guide line
    corner–stomion–corner (:func:`guided_chain`)."""
    guide = np.array([right[:2], stomion[:2], left[:2]])
    return guided_chain(local, faces, guide, right, left, border)


def guided_chain(local: F64, faces: I64, guide: F64, right: F64, left: F64,
                 border: NDArray[np.bool_]) -> I64:
    """The chain of mesh edges (vertex indices, right end first) along a guide polyline.

    local (nv, 3) face-local mm; faces (M, 3); guide (K, 2): polyline in the face plane (local x, y);
    right, left (3,): the ends in the face-local frame; border (nv,): vertices the chain avoids. The
    chain is the cheapest path between the non-border vertices nearest the ends, each edge costing its
    length × (1 + (d / GUIDE_MM)²), d the distance of its midpoint from the guide in the face plane:
    it follows the guide and, being one shortest path, is mirror symmetric on a mirror-symmetric mesh
    and guide."""
    e = _edges(faces)
    e = e[~border[e].any(1)]
    length = np.linalg.norm(local[e[:, 1]] - local[e[:, 0]], axis=1)
    d = _distance_to_polyline(0.5 * (local[e[:, 0], :2] + local[e[:, 1], :2]), guide)
    cost = length * (1.0 + (d / GUIDE_MM) ** 2)
    nv = len(local)
    g = sp.csr_matrix((np.r_[cost, cost], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(nv, nv))
    inner = np.nonzero(~border)[0]
    ends = [int(inner[np.argmin(np.linalg.norm(local[inner] - p, axis=1))]) for p in (right, left)]
    if ends[0] == ends[1]:
        raise AnimationError("the mouth corners fall on one mesh vertex; check the mouth-corner landmarks")
    dist, pred = dijkstra(g, directed=False, indices=ends[0], return_predecessors=True)
    if not np.isfinite(dist[ends[1]]):
        raise AnimationError("no path along the lip line joins the mouth corners on the face mesh; "
                             "the mouth region must be one closed surface")
    chain = [ends[1]]
    while chain[-1] != ends[0]:
        chain.append(int(pred[chain[-1]]))
    return np.array(chain[::-1], dtype=np.int64)


def cut_chain(vertices: F64, faces: I64, chain: I64) -> LipCut:
    """Cut the mesh along ``chain`` (vertex indices, right corner → left corner, see the module
    docstring for the orientation): every interior chain vertex gets a copy, appended in chain order,
    that replaces it in the triangles below the chain. vertices (nv, 3) mm, faces (M, 3) counter-
    clockwise from outside. Raises AnimationError where the mesh around the chain is not a simple
    surface (a border vertex, or a triangle touching the chain from both sides)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    nv, k = len(v), len(chain) - 2
    order = np.argsort(f.ravel(), kind="stable")
    starts = np.searchsorted(f.ravel()[order], np.arange(nv + 1))
    out = f.copy()
    below = np.zeros(len(f), dtype=bool)
    touched = np.zeros(len(f), dtype=bool)
    for i in range(1, k + 1):
        c, p, q = int(chain[i]), int(chain[i - 1]), int(chain[i + 1])
        tris = order[starts[c]:starts[c + 1]] // 3
        touched[tris] = True
        # each incident triangle as (c, a, b) counter-clockwise: next vertex a and previous vertex b
        pos = np.argmax(f[tris] == c, axis=1)
        nxt = f[tris, (pos + 1) % 3]
        prv = f[tris, (pos + 2) % 3]
        # below the chain the fan around c runs counter-clockwise from the edge c→p to the edge q→c
        t = np.nonzero(nxt == p)[0]
        fan: list[int] = []
        while len(t) == 1 and len(fan) <= len(tris):
            fan.append(int(t[0]))
            if prv[t[0]] == q:
                break
            t = np.nonzero(nxt == prv[t[0]])[0]
        if not fan or prv[fan[-1]] != q:
            raise AnimationError("the lip line runs over a border or a non-manifold part of the face mesh; "
                                 "the mouth region must be one closed surface")
        lower = tris[fan]
        below[lower] = True
        out[lower] = np.where(out[lower] == c, nv + i - 1, out[lower])
    # a triangle below the chain at one of its vertices must be below at every chain vertex it has
    on_chain = np.isin(f, chain[1:-1])
    straddle = below & (on_chain & (out < nv)).any(1)
    if straddle.any():
        raise AnimationError(f"{int(straddle.sum())} triangles touch the lip line from both sides; the "
                             "mesh around the mouth is too coarse to cut there")
    side = np.where(below, -1, np.where(touched, 1, 0)).astype(np.int8)
    return LipCut(np.concatenate([v, v[chain[1:-1]]]), out, np.asarray(chain, dtype=np.int64), side)


def side_of_slit(local: F64, line: F64, band_mm: float) -> I8:
    """+1 above the slit, -1 below, 0 beside the mouth (beyond a corner's x, within CORNER_MARGIN_MM)
    or farther than ``band_mm`` from it, for points ``local`` (N, 3) in the face-local frame, mm.
    ``line`` (K, 2): the slit polyline (the chain's local x, y) from the right corner to the left one;
    above and below are measured along y from the polyline at the point's x."""
    x = local[:, 0]
    xs = np.maximum.accumulate(line[:, 0])          # a chain that steps back in x: keep it a function of x
    y_line = np.interp(x, xs, line[:, 1])
    dy = local[:, 1] - y_line
    inside = (x > xs[0] + CORNER_MARGIN_MM) & (x < xs[-1] - CORNER_MARGIN_MM) & (np.abs(dy) < band_mm)
    out: I8 = np.where(inside, np.where(dy > 0, 1, -1), 0).astype(np.int8)
    return out
