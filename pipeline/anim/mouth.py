"""The render mesh cut along the lip line, and the mouth interior (pure functions, model frame, mm).

The full-resolution textured mesh follows the simulation surface through an embedding
(pipeline.anim.embed). The simulation surface is cut along the lip line (pipeline.anim.lipcut); the
render mesh must be cut the same way, or its triangles across the slit stretch over the open mouth
and the lip texture bridges the gap. :func:`build_render_mesh`:

* welds the UV-split render mesh (UV seams closed), finds the chain of its edges that follows the
  simulation slit from corner to corner (:func:`pipeline.anim.lipcut.guided_chain`, guided by the
  simulation chain's polyline) and cuts it (:func:`pipeline.anim.lipcut.cut_chain`);
* carries the cut back to the UV-split mesh: every split vertex of a lower-lip triangle at an interior
  chain vertex gets a copy with the same position and UV, so UV seams on the lip line stay continuous;
* sorts the vertices near the mouth into upper lip (+1) and lower lip (-1) by connectivity: the cut
  splits the band around the slit into pieces, each piece takes the side of the chain copies it holds
  (else the majority of the simulation's side rule, :func:`pipeline.anim.lipcut.side_of_slit`), so no
  render triangle has a vertex bound to each lip;
* adds a mouth interior, a dark "mouth bag": a pocket from the upper lip's cut edge back by
  ``BAG_DEPTH_MM`` (along the face's -z), across, and forward to the lower lip's cut edge, closed at
  the corners. Its upper half binds to the upper lip and its lower half to the lower lip, so it is
  folded flat inside the closed mouth at rest and opens with it;
* gives the bag a dark texel: a free spot of the texture atlas painted ``BAG_RGB``, or, when the atlas
  has none, a dark band appended under the texture (the other UVs rescaled to keep their texels).

Vertex order: the input vertices (unchanged), then the lower copies, then the bag's vertices, so the
first ``n_input`` vertices of every output are the input mesh's.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.anim.lipcut import cut_chain, guided_chain, side_of_slit
from pipeline.anim.skin import unique_edges, weld_vertices

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
I8 = NDArray[np.int8]
U8 = NDArray[np.uint8]

BAG_DEPTH_MM = 4.0            # how far behind the lips' cut edges the back of the mouth bag sits
FLOOR_DEPTH = 0.75            # the floor's depth / the roof's: unequal, so the folded pocket's corner
                              # normals do not cancel at rest (a zero normal is invalid glTF)
BAG_RGB = (42, 16, 18)        # mouth-interior colour (dark red-brown), RGB
PATCH_RADIUS_PX = 6           # radius of the dark spot painted into a free part of the atlas, texels
BAND_ROWS = 8                 # dark rows appended under a texture with no free spot
GUTTER_ROWS = 2               # rows repeating the texture's bottom edge above that band (no bleeding)


@dataclass(frozen=True)
class RenderMesh:
    """The textured render mesh cut along the lip line, with the mouth bag.

    vertices (N, 3) model frame mm; faces (M, 3) counter-clockwise from outside; uv (N, 2) OBJ
    convention (v up); texture (H, W, 3) RGB uint8; side (N,) int8: lip each vertex binds to (+1
    upper, -1 lower, 0 either); n_input: the input's vertices, first in order; seam (S, 2): pairs
    (upper vertex, lower copy) that coincide at rest along the cut; bag_faces (M,) bool: the mouth
    bag's triangles; chain (K, 3) mm: the welded render chain's positions, right corner first."""

    vertices: F64
    faces: I64
    uv: F64
    texture: U8
    side: I8
    n_input: int
    seam: I64
    bag_faces: NDArray[np.bool_]
    chain: F64

    @property
    def n_surface(self) -> int:
        """Vertices of the textured surface (the input's and the cut's copies); the bag's follow."""
        return self.n_input + len(self.seam)


def cut_render_mesh(vertices: F64, faces: I64, local: F64, slit: F64, band_mm: float
                    ) -> tuple[I64, I64, I64, I8, I64]:
    """Cut a UV-split mesh along the simulation slit.

    vertices (N, 3) mm; faces (M, 3); local (N, 3): the vertices in the face-local frame; slit (K, 3):
    the simulation chain in that frame, right corner first; band_mm: the side rule's reach.
    Returns faces (M', 3) over the input vertices followed by the copies (faces that welding makes
    degenerate are dropped: zero area), source (C,): the split vertex each copy copies, seam (C, 2)
    (original, copy), side (N + C,) and the render chain (K,): per welded chain vertex its first split
    vertex, right corner first."""
    wv, weld = weld_vertices(vertices)
    wf_all = weld[np.asarray(faces, dtype=np.int64)]
    keep = (wf_all[:, 0] != wf_all[:, 1]) & (wf_all[:, 1] != wf_all[:, 2]) & (wf_all[:, 2] != wf_all[:, 0])
    wf, sf = wf_all[keep], np.asarray(faces, dtype=np.int64)[keep]
    wl = np.zeros_like(wv)
    wl[weld] = local
    edges, border_e = unique_edges(wf)
    border = np.zeros(len(wv), dtype=bool)
    border[edges[border_e].ravel()] = True
    line = slit[:, :2]
    chain = guided_chain(wl, wf, line, slit[0], slit[-1], border)
    cut = cut_chain(wv, wf, chain)
    nw, n = len(wv), len(vertices)
    # a split vertex in a lower-lip triangle at an interior chain vertex gets its own copy
    lower = cut.faces >= nw
    src = np.unique(sf[lower])
    copy_of = np.full(n, -1, dtype=np.int64)
    copy_of[src] = n + np.arange(len(src))
    out = sf.copy()
    out[lower] = copy_of[sf[lower]]

    # sides on the welded cut mesh, then carried to the split vertices and their copies
    cl = np.concatenate([wl, wl[chain[1:-1]]])
    g = side_of_slit(cl, line, band_mm).astype(np.int64)
    g[chain[1:-1]], g[nw:] = 1, -1
    g[chain[[0, -1]]] = 0                                  # the corners join both lips
    e = np.concatenate([cut.faces[:, [0, 1]], cut.faces[:, [1, 2]], cut.faces[:, [2, 0]]])
    e = e[(g[e[:, 0]] != 0) & (g[e[:, 1]] != 0)]
    m = len(cl)
    _, comp = connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m)),
                                   directed=False)
    on_chain = np.zeros(m, dtype=bool)
    on_chain[chain[1:-1]], on_chain[nw:] = True, True
    vote = np.bincount(comp, weights=np.where(on_chain, 1e6, 1.0) * g, minlength=comp.max() + 1)
    up = np.bincount(comp, weights=(on_chain & (g > 0)).astype(float), minlength=comp.max() + 1)
    down = np.bincount(comp, weights=(on_chain & (g < 0)).astype(float), minlength=comp.max() + 1)
    label = np.sign(vote).astype(np.int64)
    mixed = (up > 0) & (down > 0)                          # the cut did not separate this piece
    wside = np.where(g == 0, 0, np.where(mixed[comp], g, label[comp]))
    wcopy = np.full(nw, -1, dtype=np.int64)
    wcopy[chain[1:-1]] = np.arange(nw, nw + len(chain) - 2)
    side = np.r_[wside[weld], wside[wcopy[weld[src]]]].astype(np.int8)
    return out, src, np.stack([src, copy_of[src]], 1), side, _first_split(chain, weld)


def _first_split(chain: I64, weld: I64) -> I64:
    """For each welded chain vertex, the first split vertex that welds to it."""
    first = np.full(int(weld.max()) + 1, len(weld), dtype=np.int64)
    np.minimum.at(first, weld, np.arange(len(weld)))
    out: I64 = first[chain]
    return out


def mouth_bag(chain: F64, inward: F64, depth_mm: float = BAG_DEPTH_MM) -> tuple[F64, I64, I8]:
    """The mouth bag along a lip chain.

    chain (K, 3) mm: the cut's positions right corner → left corner; inward (3,): unit direction into
    the mouth (model frame). Rows per interior chain vertex: upper edge (at the chain), upper back
    (``depth_mm`` inward, less within ``depth_mm`` of a corner so the pocket closes there), lower back
    (FLOOR_DEPTH of that), lower edge; the two corners are single vertices. Returns vertices (2 + 4 (K-2), 3), faces
    (counter-clockwise seen from inside the open mouth: roof facing down, back wall facing out, floor
    facing up) and sides (+1 upper rows, -1 lower rows, 0 corners)."""
    k = len(chain) - 2
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(chain, axis=0), axis=1))]
    depth = depth_mm * np.clip(np.minimum(arc, arc[-1] - arc) / depth_mm, 0.0, 1.0)[1:-1]
    inner = chain[1:-1]
    step = depth[:, None] * inward
    v = np.concatenate([chain[[0, -1]], inner, inner + step, inner + FLOOR_DEPTH * step, inner])
    rows = [np.r_[0, 2 + r * k + np.arange(k), 1] for r in range(4)]
    side = np.r_[0, 0, np.ones(2 * k), -np.ones(2 * k)].astype(np.int8)

    def strip(a: I64, b: I64) -> I64:
        # normal along (chain direction) × (b − a)
        t = np.concatenate([np.stack([a[:-1], a[1:], b[1:]], 1), np.stack([a[:-1], b[1:], b[:-1]], 1)])
        return t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])]

    f = np.concatenate([strip(rows[1], rows[0]), strip(rows[2], rows[1]), strip(rows[3], rows[2])])
    return v, f.astype(np.int64), side


def dark_texel(texture: U8, uv: F64, faces: I64, rgb: tuple[int, int, int] = BAG_RGB) -> tuple[U8, F64, F64]:
    """A texel of colour ``rgb`` for the mouth bag.

    texture (H, W, 3) RGB; uv (N, 2) OBJ convention; faces (M, 3). Paints a spot of radius
    PATCH_RADIUS_PX in the largest part of the atlas no triangle covers (2 texels of margin), or, when
    there is none that large, appends GUTTER_ROWS repeating the bottom row and BAND_ROWS of ``rgb``
    under the texture and rescales v so every texel keeps its place. Returns the texture, the uv (N, 2)
    and the dark spot's uv (2,)."""
    tex = np.array(texture, dtype=np.uint8, copy=True)
    h, w = tex.shape[:2]
    px = np.stack([uv[:, 0] * w, (1.0 - uv[:, 1]) * h], 1)
    covered = np.zeros((h, w), np.uint8)
    cv2.fillPoly(covered, list(np.round(px[faces] * 16).astype(np.int32)), 255, lineType=cv2.LINE_8, shift=4)
    grown = cv2.dilate(covered, np.ones((5, 5), np.uint8))
    free = cv2.distanceTransform((grown == 0).astype(np.uint8), cv2.DIST_L2, 5)
    if free.max() >= PATCH_RADIUS_PX + 1:
        cy, cx = np.unravel_index(int(np.argmax(free)), free.shape)
        cv2.circle(tex, (int(cx), int(cy)), PATCH_RADIUS_PX, tuple(int(c) for c in rgb), -1)
        return tex, np.asarray(uv, dtype=np.float64), np.array([(cx + 0.5) / w, 1.0 - (cy + 0.5) / h])
    band = np.concatenate([np.repeat(tex[-1:], GUTTER_ROWS, axis=0),
                           np.full((BAND_ROWS, w, 3), rgb, np.uint8)])
    extra = len(band)
    out_uv = np.stack([uv[:, 0], (uv[:, 1] * h + extra) / (h + extra)], 1)
    return np.concatenate([tex, band]), out_uv, np.array([0.5, 0.5 * BAND_ROWS / (h + extra)])


def build_render_mesh(vertices: F64, faces: I64, uv: F64, texture: U8, local: F64, slit: F64,
                      inward: F64, band_mm: float) -> RenderMesh:
    """The render mesh cut along the simulation slit, with the mouth bag (module docstring).

    vertices (N, 3) model mm, faces (M, 3), uv (N, 2) OBJ convention, texture (H, W, 3) RGB: the input
    textured mesh; local (N, 3): its vertices in the face-local frame; slit (K, 3): the simulation
    chain in that frame, right corner first; inward (3,): unit model-frame direction into the
    mouth; band_mm: the side rule's reach above and below the slit."""
    v = np.asarray(vertices, dtype=np.float64)
    f, src, seam, side, chain = cut_render_mesh(v, faces, local, slit, band_mm)
    cut_v = np.concatenate([v, v[src]])
    tex, cut_uv, dark = dark_texel(texture, uv, np.asarray(faces, dtype=np.int64))
    cut_uv = np.concatenate([cut_uv, cut_uv[src]])
    bag_v, bag_f, bag_side = mouth_bag(v[chain], inward)
    n_cut = len(cut_v)
    return RenderMesh(np.concatenate([cut_v, bag_v]), np.concatenate([f, bag_f + n_cut]),
                      np.concatenate([cut_uv, np.tile(dark, (len(bag_v), 1))]), tex,
                      np.r_[side, bag_side].astype(np.int8), len(v), seam,
                      np.r_[np.zeros(len(f), bool), np.ones(len(bag_f), bool)], v[chain])
