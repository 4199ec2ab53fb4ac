import numpy as np
import trimesh

from hew.mesh.query import closest_points


def test_closest_points_lie_on_their_face_and_nothing_on_the_surface_is_nearer(rng):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    vertices = sphere.vertices * rng.uniform(0.5, 2.0, size=3) + rng.normal(size=3)
    faces = sphere.faces
    points = rng.normal(size=(40, 3)) * 2.0
    distance, face, closest = closest_points(points, vertices, faces)

    assert distance.shape == (40,) and face.dtype == np.int64 and closest.shape == (40, 3)
    np.testing.assert_allclose(distance, np.linalg.norm(points - closest, axis=1), atol=1e-12)
    # the closest point is inside its triangle (barycentrics in [0, 1], on its plane)
    a, b, c = (vertices[faces[face]][:, k] for k in range(3))
    normal = np.cross(b - a, c - a)
    assert np.abs(np.einsum("ij,ij->i", closest - a, normal)).max() < 1e-9
    total = np.linalg.norm(normal, axis=1)
    areas = [np.linalg.norm(np.cross(q - closest, r - closest), axis=1) / total
             for q, r in ((b, c), (c, a), (a, b))]
    np.testing.assert_allclose(sum(areas), 1.0, atol=1e-9)
    # brute force: dense samples of every triangle are no nearer than the returned distance
    w = rng.dirichlet(np.ones(3), size=400)
    tri = vertices[faces]
    samples = np.einsum("sk,fkd->fsd", w, tri).reshape(-1, 3)
    nearest = np.sqrt(((points[:, None] - samples[None]) ** 2).sum(-1)).min(1)
    assert (nearest >= distance - 1e-12).all()
    assert (nearest - distance).max() < 0.05 * np.ptp(vertices, axis=0).max()
