"""pipeline.anim.embed: a fine mesh bound to a coarse one reproduces itself at rest, follows affine motion
exactly on the surface and rigid motion exactly off it, and stays continuous across coarse edges."""

from __future__ import annotations

import numpy as np
import trimesh

from pipeline.anim.embed import bind, deform


def _grid(n: int, size_mm: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated square plane z = 0, n × n vertices, counter-clockwise seen from +z."""
    xs = np.linspace(-size_mm / 2, size_mm / 2, n)
    gx, gy = np.meshgrid(xs, xs)
    v = np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n)], 1)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    f = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    return v, f.astype(np.int64)


def _random_affine(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    A = np.eye(3) + 0.3 * rng.standard_normal((3, 3))
    return A, rng.uniform(-20, 20, 3)


def test_rest_is_reproduced_exactly_on_a_sphere() -> None:
    coarse = trimesh.creation.icosphere(subdivisions=2, radius=60.0)
    fine = trimesh.creation.icosphere(subdivisions=4, radius=60.0)
    rng = np.random.default_rng(0)
    p = fine.vertices * (1.0 + rng.uniform(-0.02, 0.02, (len(fine.vertices), 1)))   # ±1.2 mm off the surface
    emb = bind(p, coarse.vertices, coarse.faces)
    assert np.abs(deform(emb, coarse.vertices, coarse.faces) - p).max() < 1e-9
    assert np.abs(emb.residual).max() < 1e-6          # Newton solved every point along the normal field
    assert emb.bary.min() > -1e-5                      # each point lies over its own triangle


def test_affine_motion_is_exact_for_points_on_the_surface() -> None:
    v, f = _grid(6)
    rng = np.random.default_rng(1)
    p = np.column_stack([rng.uniform(-50, 50, (500, 2)), np.zeros(500)])
    emb = bind(p, v, f)
    assert np.abs(emb.offset).max() < 1e-9
    for _ in range(3):
        A, t = _random_affine(rng)
        assert np.abs(deform(emb, v @ A.T + t, f) - (p @ A.T + t)).max() < 1e-9


def test_rigid_motion_is_exact_off_the_surface() -> None:
    coarse = trimesh.creation.icosphere(subdivisions=2, radius=60.0)
    rng = np.random.default_rng(2)
    d = rng.standard_normal((400, 3))
    p = 60.0 * d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.97, 1.03, (400, 1))
    emb = bind(p, coarse.vertices, coarse.faces)
    R = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    t = np.array([5.0, -30.0, 12.0])
    moved = deform(emb, coarse.vertices @ R.T + t, coarse.faces)
    assert np.abs(moved - (p @ R.T + t)).max() < 1e-9


def test_offset_follows_the_bent_normal_and_stays_continuous() -> None:
    """Bend a plane into a cylinder: points 1 mm above it end 1 mm outside the cylinder's surface
    (within the chord error), and neighbouring points on both sides of coarse edges stay neighbours."""
    v, f = _grid(21, 100.0)
    xs = np.linspace(-49.9, 49.9, 400)
    p = np.column_stack([xs, np.full(400, 3.3), np.ones(400)])
    emb = bind(p, v, f)
    assert np.allclose(emb.offset, 1.0, atol=1e-9)
    r = 80.0
    theta = v[:, 0] / r
    bent = np.column_stack([r * np.sin(theta), v[:, 1], r * np.cos(theta) - r])
    q = deform(emb, bent, f)
    radial = np.linalg.norm(q[:, [0, 2]] - [0.0, -r], axis=1) - r
    assert np.abs(radial - 1.0).max() < 0.05
    step = np.linalg.norm(np.diff(q, axis=0), axis=1)
    assert step.max() < 1.5 * step.min()
