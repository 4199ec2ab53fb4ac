"""Blendshapes of a template carried to a deformed avatar by deformation transfer (Sumner and
Popović 2004) through the same Jacobian / Poisson machinery that deforms the avatar.

For blendshape k, each template face's deformation gradient ``Q_f`` (3x3, from the triangle's
two edges and a scaled normal as the fourth vertex) maps the rest triangle onto the
blendshape's. The avatar's face has its own full gradient ``A_f`` relative to the template
(the same construction; on the tangent plane it equals the avatar's Jacobian ``J_f = ∇_f``).
The blendshape is applied in the template's frame and then carried by the avatar's local map:
the new Jacobians are ``A_f Q_f`` and the Poisson solve turns them into vertices. On an avatar
equal to the template this reproduces the blendshape; on one scaled by s and rotated by R it
gives ``s R`` times the offsets, where adding raw offsets would put a small head's smile on a
large one unscaled, and a turned head's jaw offsets in the wrong direction. (Classic
deformation transfer uses ``Q_f J_f``, which agrees with ``A_f Q_f`` unless the avatar is
rotated relative to the template.)

The solve is done for the offset field directly (right-hand side ``A_f (Q_f - I)``), so the
solver's relative tolerance applies to the offsets, not to the whole head. The Poisson solution
is defined up to a translation per connected component; it is fixed so that the vertices the
blendshape does not move on the template stay where they are on the avatar.
"""

from __future__ import annotations

import numpy as np

__all__ = ["deformation_gradients", "transfer_blendshapes"]


def _frames(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-face frames [F,3,3], columns ``(e1, e2, n / sqrt|n|)`` with ``n = e1 x e2``
    (Sumner–Popović's fourth vertex: the normal scaled like an edge length)."""
    p = vertices[faces]
    e1 = p[:, 1] - p[:, 0]
    e2 = p[:, 2] - p[:, 0]
    n = np.cross(e1, e2)
    n = n / np.sqrt(np.linalg.norm(n, axis=1, keepdims=True))
    return np.stack([e1, e2, n], axis=2)


def deformation_gradients(rest: np.ndarray, deformed: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per-face deformation gradients ``Q [F,3,3]`` with ``Q_f (rest frame) = deformed frame``:
    the affine map taking each rest triangle (and its scaled normal) to the deformed one."""
    faces = np.asarray(faces, dtype=np.int64)
    r = _frames(np.asarray(rest, dtype=np.float64), faces)
    d = _frames(np.asarray(deformed, dtype=np.float64), faces)
    # Q = D R^-1, i.e. solve R^T Q^T = D^T
    return np.linalg.solve(np.transpose(r, (0, 2, 1)), np.transpose(d, (0, 2, 1))).transpose(
        0, 2, 1
    )


def transfer_blendshapes(
    template,
    avatar_vertices: np.ndarray,
    *,
    names: list[str] | None = None,
    model=None,
    device=None,
    static_tol: float = 1e-9,
) -> dict[str, np.ndarray]:
    """Blendshape offsets for an avatar with the template's topology.

    Args:
        template: a HeadTemplate with ``blendshapes`` ({name: [V,3] offsets}).
        avatar_vertices: ``[V,3]`` the deformed avatar.
        names: which blendshapes (default all).
        model: a ``DeformModel`` of the template (built here when None; pass one to
            reuse its factorisation).
        static_tol: a vertex whose template offset is at most ``static_tol`` times the template's
            bounding-box diagonal counts as untouched and anchors the translation.

    Returns {name: [V,3] offsets}, so that ``avatar + offsets[name]`` is the avatar's blendshape.
    """
    from hew.geometry.model import DeformModel

    avatar = np.asarray(avatar_vertices, dtype=np.float64)
    rest = template.vertices
    faces = np.asarray(template.faces, dtype=np.int64)
    if avatar.shape != rest.shape:
        raise ValueError(
            f"avatar vertices must be {rest.shape} (the template's topology), got {avatar.shape}"
        )
    names = list(template.blendshapes) if names is None else list(names)
    unknown = [n for n in names if n not in template.blendshapes]
    if unknown:
        raise ValueError(
            f"unknown blendshapes {unknown}; the template has {list(template.blendshapes)}"
        )
    if model is None:
        model = DeformModel(rest, faces, device=device, dtype="float64")
    avatar_gradients = deformation_gradients(rest, avatar, faces)  # A_f [F,3,3]
    comp = np.asarray(model.component_of_vertex, dtype=np.int64)
    ncomp = int(model.num_components)
    scale = float(np.linalg.norm(rest.max(0) - rest.min(0)))
    zero_centroids = np.zeros((ncomp, 3))
    identity = np.eye(3)
    result: dict[str, np.ndarray] = {}
    for name in names:
        offsets = template.blendshapes[name]
        moved = np.linalg.norm(offsets, axis=1) > static_tol * scale
        if not moved.any():
            result[name] = np.zeros_like(avatar)
            continue
        q = deformation_gradients(rest, rest + offsets, faces)
        solved = model.solve(
            np.einsum("fij,fjk->fik", avatar_gradients, q - identity), zero_centroids
        )
        # Translation per component: untouched vertices keep their place; a component that the
        # blendshape moves everywhere keeps the template's mean offset, scaled like the avatar.
        for k in range(ncomp):
            members = comp == k
            still = members & ~moved
            if still.any():
                solved[members] -= solved[still].mean(0)
            else:
                ratio = _size(avatar[members]) / max(_size(rest[members]), 1e-300)
                solved[members] += ratio * offsets[members].mean(0) - solved[members].mean(0)
        result[name] = solved
    return result


def _size(points: np.ndarray) -> float:
    return float(np.sqrt(((points - points.mean(0)) ** 2).sum(1).mean()))
