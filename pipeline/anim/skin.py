"""Multi-layer skin lattice (paper Sec. 3, Fig. 7): epidermis, dermis and hypodermis node layers.

The epidermis is the (welded) face surface; the dermis and hypodermis are traced along the inward
vertex normals to the cutis thickness and to the full soft-tissue depth. Each surface triangle gives
one prismatic tissue element spanning two slabs (cutis: epidermis→dermis, subcutis: dermis→hypodermis),
and the springs are the paper's three sets: layer (S_la), connecting (S_co) and crossed (S_cr).

Units: mm, kg, s; stiffness ``k0`` is a force at unit strain in mN (= kg·mm/s²); moduli in kPa (= mN/mm²).
Node index of vertex v on layer l is ``l * nv + v`` (l = 0 epidermis, 1 dermis, 2 hypodermis).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from pipeline.anim.errors import AnimationError

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

LAYER, CONNECTING, CROSSED = 0, 1, 2
DENSITY_KG_MM3 = 1.1e-6     # soft tissue, 1100 kg/m³ (Duck 1990)
MASS_FLOOR_FRACTION = 0.2   # node mass floor, fraction of the median node mass
REPAIRED_MASS_FLOOR = 1.0   # the same at the repaired folds (see build_skin)
REPAIRED_DAMPING = 10.0     # damping factor of the thin repaired tissue at folds (see build_skin)
NORMAL_SMOOTHING = 8        # neighbour-averaging passes of the tracing normals
MIN_DEPTH_MM = 1.0          # thinnest tissue kept where the surface curves tightly
REPAIR_PASSES = 30          # fold repair passes (smoothing, thinning, tilting the tracing direction)
REPAIR_SMOOTH_PASSES = 3    # passes a folded vertex is smoothed before it is thinned


@dataclass(frozen=True)
class SkinParams:
    """Material parameters of the lattice (sources in docs/animation.md)."""

    cutis_mm: float = 2.0            # epidermis + dermis thickness (facial skin 1.5–2.5 mm)
    e_cutis_kpa: float = 60.0        # small-strain modulus of the cutis (in-vivo suction, toe region)
    e_subcutis_kpa: float = 20.0      # fat + relaxed mimetic muscle
    shear_fraction: float = 0.35     # crossed-spring modulus as a fraction of the slab modulus (G ≈ E/3)
    nonlinearity_a: float = 1.5      # exponent a of Eq. 5 (stiffening with |strain|)
    damping_per_s: tuple[float, float, float] = (20.0, 40.0, 60.0)   # mass-proportional, per node layer


@dataclass
class Skin:
    """The assembled lattice. Arrays are read-only after construction."""

    nv: int
    surface_faces: I64      # (M, 3) welded surface triangles (epidermis)
    weld: I64               # (N_in,) input vertex -> welded vertex
    rest: F64               # (3 nv, 3) rest node positions, mm
    normals: F64            # (nv, 3) outward unit vertex normals at rest
    depth: F64              # (nv,) epidermis-to-hypodermis thickness, mm
    springs: I64            # (S, 2) node pairs
    kind: NDArray[np.int8]  # (S,) LAYER / CONNECTING / CROSSED
    rest_len: F64           # (S,) mm
    k0: F64                 # (S,) mN at unit strain
    mass: F64               # (3 nv,) kg
    damping: F64            # (3 nv,) 1/s
    tets: I64               # (T, 4) tetrahedra (both 3-tet splits of each prism, 2 prisms per triangle)
    rest_sign: F64          # (T,) sign of each tetrahedron's rest volume (+1 except at tight folds)
    vertex_area: F64        # (nv,) mm², one third of the adjacent triangle areas
    boundary: NDArray[np.bool_]  # (nv,) vertex lies on the open mesh border
    fold: NDArray[np.bool_]      # (nv,) vertex at a tight fold whose inner layers were repaired (repair_folds)
    a: float


def weld_vertices(vertices: F64, tol_mm: float = 1e-4) -> tuple[F64, I64]:
    """Merge coincident vertices (UV seams). Returns welded positions and input -> welded index."""
    key = np.round(np.asarray(vertices) / tol_mm).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)                      # keep the input's order of first appearance
    remap = np.empty_like(order)
    remap[order] = np.arange(len(order))
    return np.asarray(vertices, dtype=np.float64)[first[order]], remap[inverse.ravel()]


def vertex_normals(v: F64, f: I64) -> tuple[F64, F64]:
    """Area-weighted outward vertex normals (nv, 3) and per-vertex area (nv,) mm²."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area = 0.5 * np.linalg.norm(fn, axis=1)
    n = np.zeros_like(v)
    va = np.zeros(len(v))
    for k in range(3):
        np.add.at(n, f[:, k], fn)
        np.add.at(va, f[:, k], area / 3.0)
    ln = np.linalg.norm(n, axis=1)
    if np.any(ln == 0):
        raise AnimationError("the face mesh has unreferenced or degenerate vertices; clean the mesh")
    return n / ln[:, None], va


def unique_edges(f: I64) -> tuple[I64, NDArray[np.bool_]]:
    """Unique undirected edges (E, 2) and whether each is a border edge (one adjacent triangle)."""
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    ue, counts = np.unique(e, axis=0, return_counts=True)
    return ue, counts == 1


def smooth_normals(n: F64, edges: I64, iterations: int = NORMAL_SMOOTHING) -> F64:
    """Average unit normals over mesh neighbours: the inward tracing then stays smooth across grooves
    (lip line, nostrils), so offset layers do not form slivers there."""
    nv = len(n)
    W = _adjacency(edges, nv)
    out = n.copy()
    for _ in range(iterations):
        out = out + W @ out
        out /= np.linalg.norm(out, axis=1)[:, None]
    return out


def safe_depth(v: F64, n: F64, edges: I64, depth: F64, fraction: float = 0.6) -> F64:
    """Cap the inward offset where the surface is convex so offset layers cannot fold over.

    Along an edge whose normals converge inward, the offset surfaces meet at about |Δx| / |Δn|;
    each depth is kept below ``fraction`` of that distance.
    """
    dx = v[edges[:, 1]] - v[edges[:, 0]]
    dn = n[edges[:, 1]] - n[edges[:, 0]]
    converging = (dx * dn).sum(1) > 0
    r = np.linalg.norm(dx, axis=1) / np.maximum(np.linalg.norm(dn, axis=1), 1e-9)
    cap = np.full(len(v), np.inf)
    np.minimum.at(cap, edges[converging, 0], fraction * r[converging])
    np.minimum.at(cap, edges[converging, 1], fraction * r[converging])
    return np.minimum(depth, cap)


def prism_tets(f: I64, nv: int) -> I64:
    """Tetrahedra of every prism (inner a,b,c on layer l+1, outer A,B,C on layer l), both slabs.

    A prism splits into three tetrahedra in a way that depends on the vertex order, so mirrored
    triangles would split differently; both splits (a,b,c) and (a,c,b) are kept, six tetrahedra per
    prism, so the volume term and the inversion check are mirror symmetric."""
    tets = []
    for lo in (1, 2):                      # slab between layer lo-1 (outer) and lo (inner)
        a, b, c = (f[:, k] + lo * nv for k in range(3))
        A, B, C = (f[:, k] + (lo - 1) * nv for k in range(3))
        tets += [np.stack(t, 1) for t in ((a, b, c, A), (b, c, A, B), (c, A, B, C))]
        # the split of the order (a, c, b), first two vertices swapped to keep the orientation
        tets += [np.stack(t, 1) for t in ((c, a, b, A), (b, c, A, C), (A, b, C, B))]
    return np.concatenate(tets)


def _fold_faces(rest: F64, f: I64, tets: I64) -> NDArray[np.bool_]:
    """Triangles (M,) whose prism (either slab) is folded at rest: its inner triangle turned against
    the outer one (more than ~84°), an inner node not below the outer triangle's plane, or one of its
    tetrahedra (prism_tets order) not positive."""
    nv = len(rest) // 3
    m = len(f)
    bad: NDArray[np.bool_] = np.asarray((tet_volumes(rest, tets).reshape(2, 6, m) <= 0).any(axis=(0, 1)))
    for lo in (1, 2):
        o = rest[f + (lo - 1) * nv]
        i = rest[f + lo * nv]
        no = np.cross(o[:, 1] - o[:, 0], o[:, 2] - o[:, 0])
        ni = np.cross(i[:, 1] - i[:, 0], i[:, 2] - i[:, 0])
        turned = (no * ni).sum(1) <= 0.1 * np.linalg.norm(no, axis=1) * np.linalg.norm(ni, axis=1)
        below = (((o - i) * no[:, None, :]).sum(2) > 0).all(1)
        bad |= turned | ~below
    return bad


def repair_folds(v: F64, f: I64, edges: I64, inward: F64, depth: F64,
                 cutis_mm: float) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Make every prism positive where the surface folds tightly (nostril rims, lip corners, tragus).

    There the inward offset along the smoothed normals turns prisms inside out. Each pass finds the
    folded prisms (:func:`_fold_faces`) and changes only their vertices' inner layers: the first
    REPAIR_SMOOTH_PASSES times a vertex is hit its offset (direction × depth) is moved halfway to its
    neighbours' mean (Laplacian smoothing of the inner layers, which removes the skew); after that its
    tissue is thinned (halved per pass, down to MIN_DEPTH_MM); at that depth the tracing direction
    is tilted towards the inward normals of its folded triangles (where a thin flap's two sides
    averaged the smoothed normal out). The epidermis stays exactly where it was scanned and no node is
    pinned: the repaired tissue moves like any other. Mirror-symmetric meshes stay symmetric.

    v (nv, 3) mm, f (M, 3), edges (E, 2), inward unit directions (nv, 3), depth (nv,) mm. Returns the
    inward unit directions and depths (mm) of the repaired inner layers and which vertices changed."""
    nv = len(v)
    tets = prism_tets(f, nv)
    off = inward * depth[:, None]
    hits = np.zeros(nv, dtype=np.int64)
    W = _adjacency(edges, nv)
    deg = np.maximum(np.asarray(W.sum(1)).ravel(), 1.0)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1), 1e-12)[:, None]
    for _ in range(REPAIR_PASSES):
        d = np.linalg.norm(off, axis=1)
        bad = _fold_faces(_layers(v, -off / d[:, None], d, cutis_mm), f, tets)
        if not bad.any():
            break
        verts = np.unique(f[bad])
        hits[verts] += 1
        smooth = verts[hits[verts] <= REPAIR_SMOOTH_PASSES]
        off[smooth] = 0.5 * off[smooth] + 0.5 * ((W @ off) / deg[:, None])[smooth]
        ds = np.linalg.norm(off[smooth], axis=1)
        off[smooth] *= (np.maximum(ds, MIN_DEPTH_MM) / np.maximum(ds, 1e-9))[:, None]
        late = verts[hits[verts] > REPAIR_SMOOTH_PASSES]
        thin = late[d[late] > MIN_DEPTH_MM]
        off[thin] *= (np.maximum(0.5 * d[thin], MIN_DEPTH_MM) / d[thin])[:, None]
        tilt = late[d[late] <= MIN_DEPTH_MM]
        pull = np.zeros_like(off)
        for c in range(3):
            np.add.at(pull, f[bad, c], -fn[bad])
        u = off[tilt] / d[tilt, None] + pull[tilt] / np.linalg.norm(pull[tilt], axis=1)[:, None]
        off[tilt] = u * (d[tilt] / np.linalg.norm(u, axis=1))[:, None]
    d = np.linalg.norm(off, axis=1)
    return off / d[:, None], d, hits > 0


def tet_volumes(x: F64, tets: I64) -> F64:
    """Signed volumes (T,) mm³ of tetrahedra at node positions ``x``."""
    p0 = x[tets[:, 0]]
    return np.einsum("ij,ij->i", np.cross(x[tets[:, 1]] - p0, x[tets[:, 2]] - p0), x[tets[:, 3]] - p0) / 6.0


def _layers(v: F64, n: F64, depth: F64, cutis_mm: float) -> F64:
    """Rest nodes (3 nv, 3) of the three layers traced along ``-n`` (outward n) to ``depth`` mm."""
    cutis = np.minimum(cutis_mm, 0.4 * depth)
    return np.concatenate([v, v - n * cutis[:, None], v - n * depth[:, None]])


def _adjacency(edges: I64, nv: int) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency (nv, nv) of the mesh edges."""
    return sp.csr_matrix((np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]])),
                         shape=(nv, nv))


def build_skin(vertices: F64, faces: I64, depth_fn: Callable[[F64, F64], F64], params: SkinParams,
               merge: bool = True) -> Skin:
    """Assemble the lattice from a surface mesh (model mm, counter-clockwise from outside).

    ``depth_fn(welded_vertices, outward_normals) -> depth (nv,) mm`` gives the soft-tissue depth.
    ``merge`` welds coincident vertices (UV seams); without it vertices that coincide stay apart
    (the two sides of a cut) but are traced inward along one normal, that of the surface joined
    there, so a cut changes the tissue's connectivity and nothing else.
    """
    if merge:
        v, weld = weld_vertices(vertices)
    else:
        v, weld = np.asarray(vertices, dtype=np.float64), np.arange(len(vertices), dtype=np.int64)
    f = weld[np.asarray(faces, dtype=np.int64)]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    if len(f) == 0:
        raise AnimationError("the face mesh has no triangles")
    nv = len(v)
    n, varea = vertex_normals(v, f)
    edges, border = unique_edges(f)
    if merge:
        n = smooth_normals(n, edges)
    else:
        jv, join = weld_vertices(v)
        jf = join[f]
        n = smooth_normals(vertex_normals(jv, jf)[0], unique_edges(jf)[0])[join]
    boundary = np.zeros(nv, dtype=bool)
    boundary[edges[border].ravel()] = True
    depth = np.asarray(depth_fn(v, n), dtype=np.float64)
    depth = np.maximum(safe_depth(v, n, edges, depth), MIN_DEPTH_MM)
    tets = prism_tets(f, nv)
    inward, depth, repaired = repair_folds(v, f, edges, -n, depth, params.cutis_mm)
    rest = _layers(v, -inward, depth, params.cutis_mm)
    vol = tet_volumes(rest, tets)
    rest_sign = np.sign(vol)
    if (rest_sign <= 0).mean() > 0.02:
        raise AnimationError(f"{int((rest_sign <= 0).sum())} of {len(tets)} tissue elements are inverted at "
                             "rest; the mesh normals are inconsistent (faces must be counter-clockwise "
                             "from outside)")
    cutis = np.minimum(params.cutis_mm, 0.4 * depth)

    # Springs and their stiffness (van Gelder 1998: k = E·V/|e|², here k0 = k·d = E·V/d).
    fa = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    tri_area = 0.5 * np.linalg.norm(fa, axis=1)
    e_all = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    edge_id = {tuple(e): i for i, e in enumerate(edges)}
    eidx = np.array([edge_id[tuple(e)] for e in e_all])
    edge_area = np.bincount(eidx, weights=np.tile(tri_area, 3) / 3.0, minlength=len(edges))
    t_slab = [cutis, depth - cutis]
    e_slab = [params.e_cutis_kpa, params.e_subcutis_kpa]
    # membrane thickness carried by each node layer: half of each adjacent slab
    h_layer = [0.5 * t_slab[0], 0.5 * (t_slab[0] + t_slab[1]), 0.5 * t_slab[1]]
    e_layer = [params.e_cutis_kpa, 0.5 * (params.e_cutis_kpa + params.e_subcutis_kpa), params.e_subcutis_kpa]
    S: list[I64] = []
    K: list[NDArray[np.int8]] = []
    k0: list[F64] = []
    i0, i1 = edges[:, 0], edges[:, 1]
    for layer in range(3):
        h_e = 0.5 * (h_layer[layer][i0] + h_layer[layer][i1])
        S.append(edges + layer * nv)
        K.append(np.full(len(edges), LAYER, np.int8))
        k0.append(e_layer[layer] * edge_area * h_e / np.linalg.norm(v[i1] - v[i0], axis=1))
    for s in range(2):
        S.append(np.stack([np.arange(nv) + s * nv, np.arange(nv) + (s + 1) * nv], 1))
        K.append(np.full(nv, CONNECTING, np.int8))
        k0.append(e_slab[s] * varea)                    # column of area A and length t: E·A·t/t
        t_e = 0.5 * (t_slab[s][i0] + t_slab[s][i1])
        for a_, b_ in ((i0, i1), (i1, i0)):
            S.append(np.stack([a_ + s * nv, b_ + (s + 1) * nv], 1))
            K.append(np.full(len(edges), CROSSED, np.int8))
            L = np.linalg.norm(rest[b_ + (s + 1) * nv] - rest[a_ + s * nv], axis=1)
            k0.append(params.shear_fraction * e_slab[s] * 0.5 * edge_area * t_e / L)
    springs = np.concatenate(S)
    rest_len = np.linalg.norm(rest[springs[:, 1]] - rest[springs[:, 0]], axis=1)

    node_vol = np.zeros(3 * nv)
    for k in range(4):
        np.add.at(node_vol, tets[:, k], np.abs(vol) / 8.0)         # two splits: each counts half
    # Nodes of slivers would carry almost no mass and jitter; a floor of a fifth of the median node
    # mass changes the total by well under 1 %. The thin repaired tissue at folds (nostril rims) is
    # stiff for its volume: its nodes get at least the median mass and ten times the damping, which
    # keeps the frame step well conditioned and lets them settle (mass and damping do not change any
    # equilibrium, only how it is reached; without them nostril nodes kept creeping and broke the
    # mirror symmetry of the test face by 0.28 mm).
    mass = DENSITY_KG_MM3 * node_vol
    med = np.median(mass)
    mass = np.maximum(mass, np.where(np.tile(repaired, 3), REPAIRED_MASS_FLOOR, MASS_FLOOR_FRACTION) * med)
    damping = np.repeat(np.asarray(params.damping_per_s, dtype=np.float64), nv)
    damping[np.tile(repaired, 3)] *= REPAIRED_DAMPING
    return Skin(nv, f, weld, rest, n, depth, springs, np.concatenate(K), rest_len, np.concatenate(k0),
                mass, damping, tets, rest_sign, varea, boundary, repaired, params.nonlinearity_a)

