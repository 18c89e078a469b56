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
import scipy.sparse.linalg as sla
from numpy.typing import NDArray
from scipy.optimize import linprog
from scipy.spatial import cKDTree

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
CORNER_QUALITY = 0.05       # floor of every corner's relative quality at rest (corner_quality; the guard's)
REPAIR_TARGET = 0.1         # the quality repair lifts corners to this (a margin above the floor)
QUALITY_PASSES = 40         # local passes of the quality repair (_lift_corners) ...
QUALITY_STALL = 5           # ... ended after this many passes without fewer poor triangles
SOLVE_RINGS = 2             # vertex rings around the poor triangles the joint repair moves (_solve_corners) ...
SOLVE_ROUNDS = 3            # ... in the first of these local-pass + joint-repair rounds, one ring more each round
SOLVE_ITERATIONS = 60       # its damped Gauss-Newton iterations
SOLVE_REGULARISATION = 1e-3  # its weight on the move from the start, 1/mm²
UNFOLD_PASSES = 20          # smoothing or re-meshing passes that open folds of the surface itself (unfold_surface) ...
UNFOLD_STALL = 2            # ... where this many passes in a row leave no fewer folded triangles ...
UNFOLD_RINGS = 2            # ... the smoothed region grows by a vertex ring, up to this many ...
UNFOLD_REMESHES = 2         # ... and at most this many local re-meshes where smoothing cannot help
FOLD_REACH_MM = 3.0         # tissue this near a fold of the epidermis itself counts as on it (surface_folds)
VISIBLE_SOFTNESS = 0.01     # dot-product scale of the soft worst normal (_visible_directions)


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
    """Make every prism valid where the surface folds tightly (nostril rims, lip corners, tragus):
    positive, and every corner's relative quality (:func:`corner_quality`) above CORNER_QUALITY.

    There the inward offset along the smoothed normals turns prisms inside out. Each pass finds the
    folded prisms (:func:`_fold_faces`) and changes only their vertices' inner layers: the first
    REPAIR_SMOOTH_PASSES times a vertex is hit its offset (direction × depth) is moved halfway to its
    neighbours' mean (Laplacian smoothing of the inner layers, which removes the skew); after that its
    tissue is thinned (halved per pass, down to MIN_DEPTH_MM); at that depth the tracing direction
    is tilted towards the inward normals of its folded triangles (where a thin flap's two sides
    averaged the smoothed normal out). The epidermis stays exactly where it was scanned and no node is
    pinned: the repaired tissue moves like any other. Mirror-symmetric meshes stay symmetric.
    The passes leave corners tilted nearly flat; the quality repair then lifts them: a local
    candidate pass (:func:`_lift_corners`), then a joint Gauss-Newton repair where it stalls
    (:func:`_solve_corners`), up to SOLVE_ROUNDS rounds on a wider patch each. Depths never grow
    beyond the input's. Triangles on or next to a fold of the epidermis itself (:func:`surface_folds`)
    may stay under the floor (build_skin refuses any other).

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
        # "at the floor" with a relative tolerance: the floor's rescaling leaves |off| within an ulp
        # of MIN_DEPTH_MM, and an exact test sent mirror-image vertices down different branches
        at_floor = d[late] <= MIN_DEPTH_MM * (1.0 + 1e-9)
        thin = late[~at_floor]
        off[thin] *= (np.maximum(0.5 * d[thin], MIN_DEPTH_MM) / d[thin])[:, None]
        tilt = late[at_floor]
        pull = np.zeros_like(off)
        for c in range(3):
            np.add.at(pull, f[bad, c], -fn[bad])
        u = off[tilt] / d[tilt, None] + pull[tilt] / np.linalg.norm(pull[tilt], axis=1)[:, None]
        off[tilt] = u * (d[tilt] / np.linalg.norm(u, axis=1))[:, None]
    # then every corner above the floor, never deeper than before the repair
    depth_max = np.maximum(depth, np.linalg.norm(off, axis=1))
    # a patch of the epidermis folded over itself with no unfolded tissue within two rings (a closed
    # bubble the decimation left) has nothing to lift towards: it keeps the passes' layers
    touches = np.zeros(nv, dtype=bool)
    touches[f[~surface_folds(v, f, 0.0)]] = True
    frozen = ~(touches | (W @ touches.astype(np.float64) > 0))
    lifted = off
    sines = _triangle_sines(v[f])
    for rings in range(SOLVE_RINGS, SOLVE_RINGS + SOLVE_ROUNDS):   # a wider patch each round
        lifted = _lift_corners(v, f, W, lifted, depth_max, -vertex_normals(v, f)[0], cutis_mm, frozen)
        D, H = _inner_nodes(v, lifted, cutis_mm)
        q = _prism_quality(v[f], D[f], H[f], sines).min(axis=(1, 2))
        if (q > 1.5 * CORNER_QUALITY).all():
            break
        lifted = _solve_corners(v, f, lifted, depth_max, cutis_mm, q < REPAIR_TARGET, rings, frozen)
    changed = (hits > 0) | (np.linalg.norm(lifted - off, axis=1) > 1e-9)
    d = np.linalg.norm(lifted, axis=1)
    return lifted / d[:, None], d, changed


def corner_tets(faces: I64, nv: int) -> I64:
    """Corner tetrahedra (2, 6, M, 4) of the prismatic elements of triangles ``faces`` (M, 3) whose
    vertices are numbered on ``nv`` per layer: slab 0 spans epidermis→dermis, slab 1 dermis→hypodermis;
    corners 0–2 at the inner nodes a, b, c, 3–5 at the outer A, B, C. Each is ordered so that its
    volume is positive for a prism whose outer triangle is counter-clockwise seen from outside."""
    out = np.empty((2, 6, len(faces), 4), dtype=np.int64)
    for s in range(2):
        a, b, c = (faces[:, k] + (s + 1) * nv for k in range(3))
        A, B, C = (faces[:, k] + s * nv for k in range(3))
        for k, t in enumerate(((a, b, c, A), (b, c, a, B), (c, a, b, C), (A, C, B, a), (B, A, C, b), (C, B, A, c))):
            out[s, k] = np.stack(t, 1)
    return out


def _triangle_sines(p: F64) -> F64:
    """Sines (..., 3) of the angles at the three corners of triangles p (..., 3, 3)."""
    out = np.empty(p.shape[:-1])
    for k in range(3):
        u, w = p[..., (k + 1) % 3, :] - p[..., k, :], p[..., (k + 2) % 3, :] - p[..., k, :]
        lens = np.linalg.norm(u, axis=-1) * np.linalg.norm(w, axis=-1)
        out[..., k] = np.linalg.norm(np.cross(u, w), axis=-1) / lens
    return out


def _scaled_jacobians(x: F64, c: I64) -> tuple[F64, F64]:
    """Scaled Jacobians 6V/(|u||v||w|) (T,) of tetrahedra ``c`` (T, 4) at nodes x and their gradients
    (T, 4, 3) with respect to the four nodes (1/mm)."""
    p0 = x[c[:, 0]]
    u, s, w = (x[c[:, k]] - p0 for k in (1, 2, 3))
    lu, ls, lw = (np.linalg.norm(e, axis=1) for e in (u, s, w))
    L = lu * ls * lw
    us = np.cross(u, s)
    q = np.einsum("ij,ij->i", us, w) / L
    gu = np.cross(s, w) / L[:, None] - (q / lu**2)[:, None] * u
    gs = np.cross(w, u) / L[:, None] - (q / ls**2)[:, None] * s
    gw = us / L[:, None] - (q / lw**2)[:, None] * w
    return q, np.stack([-(gu + gs + gw), gu, gs, gw], 1)


def _prism_quality(E: F64, D: F64, H: F64, sines: F64) -> F64:
    """Relative corner quality (..., 2, 6) of prisms with epidermal, dermal and hypodermal triangles
    E, D, H (..., 3, 3) mm, in :func:`corner_tets` order: each corner's scaled Jacobian divided by the
    sine ``sines`` (..., 3) of the epidermal triangle's angle at that vertex (1 for a right prism)."""
    out = np.empty(E.shape[:-2] + (2, 6))
    for s, (O, In) in enumerate(((E, D), (D, H))):
        for k in range(3):
            i, j = (k + 1) % 3, (k + 2) % 3
            for kk, (p0, p1, p2, p3) in ((k, (In[..., k, :], In[..., i, :], In[..., j, :], O[..., k, :])),
                                         (3 + k, (O[..., k, :], O[..., j, :], O[..., i, :], In[..., k, :]))):
                u, v, w = p1 - p0, p2 - p0, p3 - p0
                vol = np.einsum("...i,...i->...", np.cross(u, v), w)
                lens = np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1) * np.linalg.norm(w, axis=-1)
                out[..., s, kk] = vol / (lens * sines[..., k])
    return out


def corner_quality(rest: F64, f: I64) -> F64:
    """Relative corner quality (2, 6, M) of the prismatic elements at nodes ``rest`` (3 nv, 3) mm:
    each corner tetrahedron's scaled Jacobian 6V/(|u||v||w|) divided by that of the right prism on the
    same epidermal triangle (the sine of its angle at that vertex). 1 is a right prism, ≤ 0 inverted;
    shape only, so a thin layer or a narrow scanned triangle is not penalised for what it is."""
    nv = len(rest) // 3
    E = rest[f]
    return np.moveaxis(_prism_quality(E, rest[f + nv], rest[f + 2 * nv], _triangle_sines(E)), 0, -1)


def _inner_nodes(v: F64, off: F64, cutis_mm: float) -> tuple[F64, F64]:
    """Dermal and hypodermal nodes (..., 3) mm of vertices v at inward offsets ``off`` (as :func:`_layers`)."""
    d = np.linalg.norm(off, axis=-1)
    return v + off * (np.minimum(cutis_mm, 0.4 * d) / d)[..., None], v + off


def _incidence(f: I64, nv: int) -> tuple[I64, I64, I64]:
    """Vertex → triangle incidence sorted by vertex: start (nv + 1,) into triangle (3M,) and the
    vertex's position in it (3M,)."""
    tri = np.repeat(np.arange(len(f)), 3)
    pos = np.tile(np.arange(3), len(f))
    order = np.argsort(f.ravel(), kind="stable")
    return np.searchsorted(f.ravel()[order], np.arange(nv + 1)), tri[order], pos[order]


def _rows(start: I64, verts: I64) -> tuple[I64, I64]:
    """Incidence rows of ``verts`` and, per row, the index into ``verts`` it belongs to."""
    cnt = start[verts + 1] - start[verts]
    owner = np.repeat(np.arange(len(verts)), cnt)
    return start[verts][owner] + np.arange(len(owner)) - np.repeat(np.cumsum(cnt) - cnt, cnt), owner


def _visible_directions(u0: F64, inward_fn: F64, tri: I64, owner: I64, iterations: int = 40) -> F64:
    """Per vertex (V, 3), from u0, the unit direction that maximises the smallest dot product with the
    inward normals of its triangles (subgradient ascent): the direction an epidermal corner needs."""
    N = inward_fn[tri]
    x = u0.copy()
    for it in range(iterations):
        dots = np.einsum("ij,ij->i", N, x[owner])
        low = np.full(len(x), np.inf)
        np.minimum.at(low, owner, dots)
        # the near-worst normals weighted smoothly, not the exact worst one: at the optimum several
        # tie, and a hard choice would send mirror-image vertices different ways
        w = np.exp((low[owner] - dots) / VISIBLE_SOFTNESS)
        worst = np.zeros_like(x)
        np.add.at(worst, owner, w[:, None] * N)
        x = x + (0.5 / (1 + it)) * worst / np.linalg.norm(worst, axis=1)[:, None]
        x /= np.linalg.norm(x, axis=1)[:, None]
    return x


def surface_folds(v: F64, f: I64, reach_mm: float = FOLD_REACH_MM) -> NDArray[np.bool_]:
    """Triangles (M,) on or next to a fold of the epidermis itself (a decimated flap at a nostril
    rim): a vertex where no inward direction u has u·n > CORNER_QUALITY for all its triangles' inward
    normals n, so that no inner layer can give their epidermal corners the floor's quality, and every
    triangle with a vertex within ``reach_mm`` of that fold's triangles (the tissue squeezed between
    the fold's sides; 0: the fold's triangles only). Decided by a linear programme per vertex (max t
    with N u ≥ t, u in the unit box; its optimum bounds the unit-vector one from above), so a vertex
    is called folded only when it is."""
    fin = -np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fin /= np.maximum(np.linalg.norm(fin, axis=1), 1e-12)[:, None]
    start, tri, _ = _incidence(f, len(v))
    n_in = -vertex_normals(v, f)[0]
    folded = np.zeros(len(v), dtype=bool)
    for i in range(len(v)):
        N = fin[tri[start[i]:start[i + 1]]]
        if (N @ n_in[i]).min() > CORNER_QUALITY:
            continue                                    # the vertex normal itself will do
        lp = linprog(np.array([0.0, 0.0, 0.0, -1.0]), A_ub=np.c_[-N, np.ones(len(N))], b_ub=np.zeros(len(N)),
                     bounds=[(-1.0, 1.0)] * 3 + [(None, 1.0)])
        folded[i] = lp.status == 0 and -lp.fun <= CORNER_QUALITY
    if not folded.any() or reach_mm <= 0.0:
        return np.asarray(folded[f].any(1))
    fold_v = np.unique(f[folded[f].any(1)])
    near = cKDTree(v[fold_v]).query(v, distance_upper_bound=reach_mm)[0] < reach_mm
    out: NDArray[np.bool_] = np.asarray(near[f].any(1))
    return out


def _defective(f: I64) -> NDArray[np.bool_]:
    """Triangles (M,) on an edge that more than two triangles share or two run the same way: there the
    mesh is no oriented surface (a hole fan whose rim passes a vertex twice), so no vertex positions
    can open a fold."""
    de = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    _, di, dc = np.unique(de, axis=0, return_inverse=True, return_counts=True)
    _, ui, uc = np.unique(np.sort(de, axis=1), axis=0, return_inverse=True, return_counts=True)
    bad = (dc[di.ravel()] > 1) | (uc[ui.ravel()] > 2)
    out: NDArray[np.bool_] = np.asarray(bad.reshape(3, -1).any(0))
    return out


def _hole_loops(keep: I64, removed: I64) -> list[list[int]] | None:
    """The rims of the holes left where triangles ``removed`` (R, 3) are taken from the mesh ``keep``
    (K, 3), as simple vertex loops in the order a filling triangle must run them (a rim passing a
    vertex twice is split there). None when a rim does not close (the hole reaches a defect)."""
    he = np.concatenate([keep[:, [0, 1]], keep[:, [1, 2]], keep[:, [2, 0]]])
    kept = {(int(a), int(b)) for a, b in he}
    gone = {(int(min(a, b)), int(max(a, b))) for a, b in
            np.concatenate([removed[:, [0, 1]], removed[:, [1, 2]], removed[:, [2, 0]]])}
    nxt: dict[int, list[int]] = {}
    for a, b in sorted(kept):
        if (b, a) not in kept and (min(a, b), max(a, b)) in gone:
            nxt.setdefault(b, []).append(a)
    loops: list[list[int]] = []
    for s in sorted(nxt):
        path = [s]
        while nxt[s] or len(path) > 1:
            out = nxt.get(path[-1])
            if not out:
                return None
            q = out.pop(0)
            if q in path:
                i = path.index(q)
                loops.append(path[i:])
                path = path[:i + 1]
            else:
                path.append(q)
    return loops if all(len(lp) >= 3 for lp in loops) else None


def _refill(v: F64, f: I64, patch: NDArray[np.bool_]) -> tuple[F64, I64, I64] | None:
    """Local re-mesh: the triangles ``patch`` (M,) (but those on the open border, which stays as it
    is) removed and every hole they leave closed again, a three-vertex rim by one triangle, a longer
    one by a fan from a new vertex at its centroid. Returns the vertices (mm; those no triangle uses
    any more dropped, the new ones last), faces and each input vertex's new index (-1: dropped), or
    None when a hole does not close."""
    edges, border_e = unique_edges(f)
    on_border = {(int(a), int(b)) for a, b in edges[border_e]}
    sorted_e = np.sort(np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 1), axis=2)
    at_border = np.array([any((int(a), int(b)) in on_border for a, b in tri) for tri in sorted_e], dtype=bool)
    patch = patch & ~at_border
    loops = _hole_loops(f[~patch], f[patch])
    if loops is None or not patch.any():
        return None
    x, new = [np.asarray(v, dtype=np.float64)], [f[~patch]]
    n = len(v)
    for lp in loops:
        if len(lp) == 3:
            new.append(np.array([lp], dtype=np.int64))
            continue
        x.append(v[lp].mean(0)[None])
        new.append(np.array([[a, b, n] for a, b in zip(lp, lp[1:] + lp[:1], strict=True)], dtype=np.int64))
        n += 1
    faces = np.concatenate(new)
    used = np.zeros(n, dtype=bool)
    used[faces] = True
    index = np.where(used, np.cumsum(used) - 1, -1)
    return np.concatenate(x)[used], index[faces], index[:len(v)]


def _neighbours(f: I64, nv: int) -> tuple[sp.csr_matrix, F64, I64]:
    """Vertex adjacency (nv, nv) of mesh f, vertex degrees (nv,) and the open border's vertices."""
    edges, border_e = unique_edges(f)
    W = _adjacency(edges, nv)
    return W, np.maximum(np.asarray(W.sum(1)).ravel(), 1.0), np.unique(edges[border_e])


def unfold_surface(v: F64, f: I64, passes: int = UNFOLD_PASSES) -> tuple[F64, I64, I64]:
    """The surface with its folds (:func:`surface_folds` at reach 0: a decimated flap at a nostril rim,
    a hole fan of the scan turned back on itself, where no inner layer can make the tissue valid)
    opened. Each pass moves the vertices of the folded triangles, grown by ``rings`` vertex rings, the
    open border's excepted, halfway to their neighbours' mean (uniform weights, so a mirror-symmetric
    mesh stays symmetric); UNFOLD_STALL passes in a row that leave no fewer folded triangles grow
    ``rings`` by one, up to UNFOLD_RINGS. Where smoothing cannot help, the folded triangles are
    re-meshed (:func:`_refill`, at most UNFOLD_REMESHES times): at once where they touch an edge that
    is no oriented surface (:func:`_defective`), else when smoothing at UNFOLD_RINGS rings stalls.

    v (nv, 3) mm, f (M, 3). Returns the vertices (n, 3) mm (the re-meshes' new ones last), faces
    (M', 3) and, per input vertex, its output vertex (-1: removed by a re-mesh). Raises
    AnimationError when folds remain after ``passes``."""
    x, faces = np.array(v, dtype=np.float64), np.asarray(f, dtype=np.int64)
    index = np.arange(len(x))
    rings, remeshed, best, still = 0, 0, len(faces) + 1, 0
    folded = surface_folds(x, faces, 0.0)
    W, deg, border = _neighbours(faces, len(x))
    for _ in range(passes):
        if not folded.any():
            break
        count = int(folded.sum())
        still = still + 1 if count >= best else 0
        best = min(best, count)
        stalled = still >= UNFOLD_STALL
        defect = _defective(faces) & _touch(faces, folded)
        if remeshed < UNFOLD_REMESHES and (defect.any() or (stalled and rings == UNFOLD_RINGS)):
            redone = _refill(x, faces, folded | defect)
            if redone is not None:
                x, faces, moved_to = redone
                index = np.where(index >= 0, moved_to[index], -1)
                remeshed, rings, best, still = remeshed + 1, 0, len(faces) + 1, 0
                folded = surface_folds(x, faces, 0.0)
                W, deg, border = _neighbours(faces, len(x))
                continue
        if stalled and rings < UNFOLD_RINGS:
            rings, still = rings + 1, 0
        move = np.zeros(len(x), dtype=bool)
        move[faces[folded]] = True
        for _ in range(rings):
            move |= W @ move.astype(np.float64) > 0
        move[border] = False
        x[move] = 0.5 * x[move] + 0.5 * ((W @ x) / deg[:, None])[move]
        folded = surface_folds(x, faces, 0.0)
    if folded.any():
        raise AnimationError(f"{int(folded.sum())} triangles of the face mesh fold over (the surface turns "
                             f"back on itself) and {passes} smoothing and re-meshing passes did not open "
                             "them; smooth or re-mesh the surface there")
    return x, faces, index


def _touch(f: I64, tris: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Triangles (M,) sharing a vertex with the triangles ``tris``: those whose vertices the quality
    repair keeps (see repair_folds), with the ones it cannot lift."""
    vm = np.zeros(int(f.max()) + 1, dtype=bool)
    vm[f[tris]] = True
    out: NDArray[np.bool_] = np.asarray(vm[f].any(1))
    return out

def _lift_corners(v: F64, f: I64, W: sp.csr_matrix, off: F64, depth_max: F64, normal_in: F64,
                  cutis_mm: float, frozen: NDArray[np.bool_]) -> F64:
    """Greedy local pass of the quality repair: each vertex of a triangle whose worst corner is below
    REPAIR_TARGET takes, among candidate offsets (directions: its own, the unsmoothed inward normal, its
    neighbours' mean, the best visible one, and halfway blends; depths: its own, its neighbours' mean,
    0.7 and 0.5 of it, MIN_DEPTH_MM; never deeper than ``depth_max``), the one whose incident
    triangles' worst corner is best (ties: the smallest move), if that beats its current offset; the
    ``frozen`` vertices keep theirs. All
    vertices move at once (Jacobi), so the result does not depend on the vertex order."""
    nv = len(v)
    sines = _triangle_sines(v[f])
    deg = np.maximum(np.asarray(W.sum(1)).ravel(), 1.0)
    start, tri, pos = _incidence(f, nv)
    fin = -np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fin /= np.maximum(np.linalg.norm(fin, axis=1), 1e-12)[:, None]
    best_bad = len(f) + 1
    stall = 0
    for _ in range(QUALITY_PASSES):
        D, H = _inner_nodes(v, off, cutis_mm)
        bad = (_prism_quality(v[f], D[f], H[f], sines).min(axis=(1, 2)) < REPAIR_TARGET) & ~frozen[f].all(1)
        n_bad = int(bad.sum())
        stall = 0 if n_bad < best_bad else stall + 1
        best_bad = min(best_bad, n_bad)
        if n_bad == 0 or stall >= QUALITY_STALL:
            break
        verts = np.unique(f[bad])
        verts = verts[~frozen[verts]]
        rows, owner = _rows(start, verts)
        d = np.linalg.norm(off, axis=1)
        lap = (W @ off) / deg[:, None]
        dl = np.linalg.norm(lap, axis=1)
        own, lap_u = off[verts] / d[verts, None], lap[verts] / dl[verts, None]
        seen = _visible_directions(normal_in[verts], fin, tri[rows], owner)
        dirs = [own, normal_in[verts], lap_u, seen]
        dirs += [0.5 * (own + x) for x in dirs[1:]] + [0.5 * (normal_in[verts] + lap_u)]
        dmax = depth_max[verts]
        depths = [np.clip(x, MIN_DEPTH_MM, dmax) for x in
                  (d[verts], ((W @ d) / deg)[verts], 0.7 * d[verts], 0.5 * d[verts], np.full(len(verts), MIN_DEPTH_MM))]
        cands = [x / np.linalg.norm(x, axis=1)[:, None] * y[:, None] for x in dirs for y in depths]
        cands.append(lap_u * np.clip(dl[verts], MIN_DEPTH_MM, dmax)[:, None])
        C = np.stack(cands, 1)                                          # (V, K, 3), candidate 0 = current
        t = tri[rows]
        Of = np.repeat(off[f[t]][:, None], C.shape[1], 1)               # (R, K, 3, 3)
        Of[np.arange(len(rows)), :, pos[rows]] = C[owner]
        Ev = np.broadcast_to(v[f[t]][:, None], Of.shape)
        Dv, Hv = _inner_nodes(Ev, Of, cutis_mm)
        q = _prism_quality(Ev, Dv, Hv, sines[t][:, None]).min(axis=(2, 3))   # (R, K)
        score = np.full(C.shape[:2], np.inf)
        np.minimum.at(score, owner, q)
        # the best score, then the smallest move, each compared with a tolerance so that mirror-image
        # vertices (equal up to round-off) choose alike
        s = np.minimum(score, REPAIR_TARGET)
        top = s >= s.max(1, keepdims=True) - 1e-9
        move = np.where(top, np.round(np.linalg.norm(C - C[:, :1], axis=2), 6), np.inf)
        pick = move.argmin(1)
        better = s[np.arange(len(verts)), pick] > s[:, 0] + 1e-6
        off = off.copy()
        off[verts[better]] = C[better, pick[better]]
    return off


def _solve_corners(v: F64, f: I64, off: F64, depth_max: F64, cutis_mm: float, bad: NDArray[np.bool_],
                   rings: int, frozen: NDArray[np.bool_]) -> F64:
    """Joint quality repair where the local pass stalls (a corner one vertex cannot fix alone): damped
    Gauss-Newton (Levenberg-Marquardt) on the offsets of the vertices within ``rings`` rings of the
    ``bad`` triangles. Residuals: every corner of their triangles below REPAIR_TARGET,
    (REPAIR_TARGET − q)/REPAIR_TARGET; the move from the start, √SOLVE_REGULARISATION·Δ; the depth
    above ``depth_max`` or below MIN_DEPTH_MM (×10 per mm). ``frozen`` vertices stay. Stops when
    every corner is 1.5× above the floor."""
    nv = len(v)
    mov = np.zeros(nv, dtype=bool)
    mov[f[bad]] = True
    for _ in range(rings):
        mov[f[mov[f].any(1)]] = True
    mov &= ~frozen
    el = mov[f].any(1)
    cs = corner_tets(f, nv)[:, :, el].reshape(-1, 4)
    sn = np.broadcast_to(_triangle_sines(v[f[el]]).T[None, [0, 1, 2, 0, 1, 2]], (2, 6, int(el.sum()))).reshape(-1)
    idx = np.nonzero(mov)[0]
    col = np.full(nv, -1)
    col[idx] = np.arange(len(idx))
    k, nc = len(idx), len(cs)
    reg = np.sqrt(SOLVE_REGULARISATION)
    start = off[idx].copy()

    def residual(o: F64, jac: bool) -> tuple[F64, F64, sp.csr_matrix | None]:
        D, H = _inner_nodes(v, o, cutis_mm)
        q, g = _scaled_jacobians(np.concatenate([v, D, H]), cs)
        q = q / sn
        d = np.linalg.norm(o[idx], axis=1)
        r = np.concatenate([np.maximum(REPAIR_TARGET - q, 0.0) / REPAIR_TARGET, reg * (o[idx] - start).ravel(),
                            10.0 * np.maximum(d - depth_max[idx], 0.0), 10.0 * np.maximum(MIN_DEPTH_MM - d, 0.0)])
        if not jac:
            return r, q, None
        act = q < REPAIR_TARGET
        g = g * (-act.astype(np.float64) / (sn * REPAIR_TARGET))[:, None, None]
        dv = np.linalg.norm(o, axis=1)
        oh = o / dv[:, None]
        R, Cl, V = [np.arange(3 * k) + nc], [np.arange(3 * k)], [np.full(3 * k, reg)]
        for j in range(4):
            node = cs[:, j]
            layer, vert = node // nv, node % nv
            gj = g[:, j]
            # a dermal node sits at min(cutis, 0.4 d) along the offset: its chain rule
            thin = 0.4 * dv[vert] < cutis_mm
            tang = gj - np.einsum("ij,ij->i", gj, oh[vert])[:, None] * oh[vert]
            gd = np.where(thin[:, None], 0.4 * gj, (cutis_mm / dv[vert])[:, None] * tang)
            gm = np.where((layer == 2)[:, None], gj, gd)
            rr = np.nonzero((layer > 0) & (col[vert] >= 0) & act)[0]
            for a in range(3):
                R.append(rr)
                Cl.append(3 * col[vert[rr]] + a)
                V.append(gm[rr, a])
        over, under = d > depth_max[idx], d < MIN_DEPTH_MM
        for a in range(3):
            R += [nc + 3 * k + np.arange(k), nc + 4 * k + np.arange(k)]
            Cl += [3 * np.arange(k) + a] * 2
            V += [10.0 * over * oh[idx, a], -10.0 * under * oh[idx, a]]
        J = sp.csr_matrix((np.concatenate(V), (np.concatenate(R), np.concatenate(Cl))), shape=(nc + 5 * k, 3 * k))
        return r, q, J

    o = off.copy()
    r, q, J = residual(o, True)
    mu = 1e-3
    for _ in range(SOLVE_ITERATIONS):
        if q.min() >= 1.5 * CORNER_QUALITY or J is None:
            break
        JtJ = (J.T @ J).tocsc()
        grad = J.T @ r
        dg = np.maximum(JtJ.diagonal(), 1e-6)
        for _ in range(10):
            trial = o.copy()
            trial[idx] += sla.spsolve(JtJ + sp.diags(mu * dg), -grad).reshape(-1, 3)
            r_trial = residual(trial, False)[0]
            if float(r_trial @ r_trial) < float(r @ r):
                mu = max(mu / 3.0, 1e-9)
                break
            mu *= 4.0
        else:
            break                                     # no decrease: as good as it gets
        o = trial
        r, q, J = residual(o, True)
    return o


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
    poor = (corner_quality(rest, f) <= CORNER_QUALITY).any(axis=(0, 1))
    if poor.any() and (poor := poor & ~_touch(f, surface_folds(v, f))).any():
        raise AnimationError(f"{int(poor.sum())} of {len(f)} tissue elements keep a corner flatter than "
                             f"{CORNER_QUALITY} of a right prism after the fold repair; the simulation mesh "
                             "is too rough there (use more simulation triangles or smooth the surface)")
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

