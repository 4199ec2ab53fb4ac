"""The ControlNetMediaPipeFace conditioning image, drawn from projected mesh landmarks.

``CrucibleAI/ControlNetMediaPipeFace`` was trained on images drawn by the MediaPipe-face annotator
(``controlnet_aux.mediapipe_face``): black background, the FACEMESH contour groups as 2 px lines in
one colour per group, and the two pupils as 4 x 4 px squares. We draw the same image from the
template's vertex-anchored landmarks projected with the render camera (as HeadEvolver does), with
Warp kernels (``hew_kernels.draw``) on the landmarks' device, for a whole batch of views at once: no
OpenCV, no per-view Python, nothing read back from the GPU.

Pixel convention (nvdiffrast's): landmark ``(x, y)`` is in pixels, ``x`` right and ``y`` down,
pixel ``(row, col)`` covering ``[col, col + 1) x [row, row + 1)``; so a landmark lies in pixel
``(floor(y), floor(x))``. Like the annotator (MediaPipe floors normalised coordinates to pixel
indices before ``cv2.line``), each line runs between the centres of its end points' pixels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import warp as wp

from hew.device import device_constant, torch_stream_scope, warp_device_of, warp_view
from hew.errors import HewError
from hew_kernels import draw

# The FACEMESH_CONTOURS groups (MediaPipe face_mesh_connections, Apache-2.0) as the annotator uses
# them. left/right are the subject's own: the left eye (263 ... 362) is on the image's right in an
# unmirrored frontal view.
FACE_OVAL = (
    (10, 338), (338, 297), (297, 332), (332, 284), (284, 251), (251, 389), (389, 356), (356, 454),
    (454, 323), (323, 361), (361, 288), (288, 397), (397, 365), (365, 379), (379, 378), (378, 400),
    (400, 377), (377, 152), (152, 148), (148, 176), (176, 149), (149, 150), (150, 136), (136, 172),
    (172, 58), (58, 132), (132, 93), (93, 234), (234, 127), (127, 162), (162, 21), (21, 54),
    (54, 103), (103, 67), (67, 109), (109, 10),
)  # fmt: skip
LIPS = (
    (61, 146), (146, 91), (91, 181), (181, 84), (84, 17), (17, 314), (314, 405), (405, 321),
    (321, 375), (375, 291), (61, 185), (185, 40), (40, 39), (39, 37), (37, 0), (0, 267),
    (267, 269), (269, 270), (270, 409), (409, 291), (78, 95), (95, 88), (88, 178), (178, 87),
    (87, 14), (14, 317), (317, 402), (402, 318), (318, 324), (324, 308), (78, 191), (191, 80),
    (80, 81), (81, 82), (82, 13), (13, 312), (312, 311), (311, 310), (310, 415), (415, 308),
)  # fmt: skip
LEFT_EYE = (
    (263, 249), (249, 390), (390, 373), (373, 374), (374, 380), (380, 381), (381, 382), (382, 362),
    (263, 466), (466, 388), (388, 387), (387, 386), (386, 385), (385, 384), (384, 398), (398, 362),
)  # fmt: skip
LEFT_EYEBROW = (
    (276, 283), (283, 282), (282, 295), (295, 285), (300, 293), (293, 334), (334, 296), (296, 336),
)  # fmt: skip
RIGHT_EYE = (
    (33, 7), (7, 163), (163, 144), (144, 145), (145, 153), (153, 154), (154, 155), (155, 133),
    (33, 246), (246, 161), (161, 160), (160, 159), (159, 158), (158, 157), (157, 173), (173, 133),
)  # fmt: skip
RIGHT_EYEBROW = (
    (46, 53), (53, 52), (52, 65), (65, 55), (70, 63), (63, 105), (105, 66), (66, 107),
)  # fmt: skip

# (name, connections, final RGB) in the annotator's drawing order: a later group overwrites an
# earlier one where lines cross. The annotator draws BGR tuples and flips the channels at the end;
# these are the flipped (final) values.
CONTOUR_GROUPS: tuple[tuple[str, tuple[tuple[int, int], ...], tuple[int, int, int]], ...] = (
    ("face_oval", FACE_OVAL, (10, 200, 10)),
    ("left_eye", LEFT_EYE, (10, 200, 180)),
    ("left_eyebrow", LEFT_EYEBROW, (10, 220, 180)),
    ("right_eye", RIGHT_EYE, (180, 200, 10)),
    ("right_eyebrow", RIGHT_EYEBROW, (180, 220, 10)),
    ("lips", LIPS, (10, 180, 10)),
)
RIGHT_PUPIL = 468  # iris centres of the 478-landmark (refined) model
LEFT_PUPIL = 473
RIGHT_PUPIL_RGB = (250, 200, 10)
LEFT_PUPIL_RGB = (10, 200, 250)
NUM_LANDMARKS = 468
NUM_LANDMARKS_REFINED = 478


class ConditionInputError(HewError, ValueError):
    """Landmarks, visibility or image size given to the condition drawer are malformed."""


def _eye_landmarks(connections: Sequence[tuple[int, int]]) -> list[int]:
    return sorted({i for edge in connections for i in edge})


def _segment_table() -> tuple[np.ndarray, np.ndarray]:
    """All contour connections in drawing order: ``(edges [S, 2] int64, colour index [S])``, where
    colour index ``g + 1`` is ``CONTOUR_GROUPS[g]`` (0 is the background)."""
    edges, colour = [], []
    for g, (_, connections, _) in enumerate(CONTOUR_GROUPS):
        edges.extend(connections)
        colour.extend([g + 1] * len(connections))
    return np.asarray(edges, dtype=np.int64), np.asarray(colour, dtype=np.int64)




def palette() -> np.ndarray:
    """Colours ``[len(CONTOUR_GROUPS) + 3, 3]`` uint8: background, each group, right and left pupil,
    indexed as the drawer's label image is."""
    rows = [(0, 0, 0)] + [rgb for _, _, rgb in CONTOUR_GROUPS] + [RIGHT_PUPIL_RGB, LEFT_PUPIL_RGB]
    return np.asarray(rows, dtype=np.uint8)


def pupil_positions(
    landmarks: torch.Tensor, visible: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Right and left pupil positions and visibility.

    landmarks [B, N, 2], visible [B, N] bool, N = 468 or 478.
    Returns ``(positions [B, 2, 2], visible [B, 2])``, row 0 the right pupil, row 1 the left.
    With 478 landmarks these are landmarks 468 and 473. With 468 (no iris) each pupil is the
    centroid of its eye contour, visible when at least half of that contour's landmarks are.
    """
    if landmarks.shape[1] >= NUM_LANDMARKS_REFINED:
        idx = device_constant("pupil_landmarks", landmarks.device, lambda: torch.tensor(
            [RIGHT_PUPIL, LEFT_PUPIL], device=landmarks.device))
        return landmarks.index_select(1, idx), visible.index_select(1, idx)
    positions, shown = [], []
    for side, eye in (("right", RIGHT_EYE), ("left", LEFT_EYE)):
        ids = device_constant(f"eye_landmarks_{side}", landmarks.device,
                              lambda e=eye: torch.as_tensor(np.asarray(_eye_landmarks(e)),
                                                            device=landmarks.device))
        positions.append(landmarks.index_select(1, ids).mean(dim=1))
        shown.append(visible.index_select(1, ids).float().mean(dim=1) >= 0.5)
    return torch.stack(positions, dim=1), torch.stack(shown, dim=1)


def _check_inputs(landmarks, visible, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    landmarks = torch.as_tensor(landmarks)
    if landmarks.ndim != 3 or landmarks.shape[-1] != 2:
        raise ConditionInputError(
            f"landmarks must be [B, N, 2] pixel coordinates, got shape {tuple(landmarks.shape)}"
        )
    if landmarks.shape[1] not in (NUM_LANDMARKS, NUM_LANDMARKS_REFINED):
        raise ConditionInputError(
            f"landmarks must hold the {NUM_LANDMARKS} MediaPipe face-mesh landmarks (or "
            f"{NUM_LANDMARKS_REFINED} with irises) in MediaPipe's order, got {landmarks.shape[1]}"
        )
    if not torch.is_floating_point(landmarks):
        landmarks = landmarks.float()
    if visible is None:
        visible = torch.ones(landmarks.shape[:2], dtype=torch.bool, device=landmarks.device)
    visible = torch.as_tensor(visible, device=landmarks.device)
    if tuple(visible.shape) != tuple(landmarks.shape[:2]):
        raise ConditionInputError(
            f"visible must be [B, N] = {tuple(landmarks.shape[:2])}, got {tuple(visible.shape)}"
        )
    if int(height) < 1 or int(width) < 1:
        raise ConditionInputError(f"image size must be positive, got {height} x {width}")
    return landmarks, visible.bool()


def _in_image(p: torch.Tensor, height: int, width: int) -> torch.Tensor:
    # MediaPipe drops a landmark whose normalised coordinate leaves [0, 1]; NaNs fail this too.
    return (p[..., 0] >= 0) & (p[..., 0] <= width) & (p[..., 1] >= 0) & (p[..., 1] <= height)


def _pixel_index(p: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(column, row) int64 [..., 2] of the pixel holding each point (NaN as 0), clamped like
    MediaPipe's min(floor(x * W), W - 1)."""
    p = torch.nan_to_num(p)
    col = torch.clamp(torch.floor(p[..., 0]), 0, width - 1)
    row = torch.clamp(torch.floor(p[..., 1]), 0, height - 1)
    return torch.stack([col, row], dim=-1).long()


def draw_mediapipe_face_labels(
    landmarks: torch.Tensor,
    visible: torch.Tensor | None,
    height: int,
    width: int,
    thickness: float = 2.0,
    pupil_size: int = 4,
) -> torch.Tensor:
    """Label image of the MediaPipe-face drawing: which colour of ``palette()`` each pixel gets.

    landmarks [B, N, 2] float pixels (module docstring for the convention), N = 468 or 478;
    visible [B, N] bool (None: all visible), False for landmarks hidden by the head itself.
    Returns labels [B, H, W] int64: 0 background, ``g + 1`` for ``CONTOUR_GROUPS[g]``,
    ``len(CONTOUR_GROUPS) + 1`` the right pupil, ``+ 2`` the left pupil.

    A connection is drawn when both its end points are visible and inside the image, as every
    pixel whose centre lies within ``thickness / 2`` of the segment between the end points' pixel
    centres (a capsule, like cv2's thick lines with round caps). Pupils are ``pupil_size`` squares
    covering rows and columns ``floor(p) - pupil_size // 2`` to ``floor(p) + pupil_size // 2 - 1``
    (the annotator's ``image[y - 2:y + 2, x - 2:x + 2]``), drawn last. Drawn by the Warp kernels
    of ``hew_kernels.draw`` on the landmarks' device: no read-back from the GPU.
    """
    landmarks, visible = _check_inputs(landmarks, visible, height, width)
    if thickness <= 0:
        raise ConditionInputError(f"thickness must be positive, got {thickness}")
    device = landmarks.device
    batch = landmarks.shape[0]
    pts = landmarks.detach().float()  # a drawing: no gradient flows through it
    edges_np, colour_np = _segment_table()
    shown = visible & _in_image(pts, height, width)
    ends = _pixel_index(pts, height, width).to(torch.int32)
    pupils, pupil_shown = pupil_positions(pts, visible)
    pupil_shown = pupil_shown & _in_image(pupils, height, width)
    corner = torch.floor(torch.nan_to_num(pupils)).clamp(-(2**30), 2**30).to(torch.int32)
    best = torch.full((batch, height, width), -1, dtype=torch.int32, device=device)
    num_segments = len(edges_np)
    with torch_stream_scope(best):
        wdev = warp_device_of(best)
        edges = device_constant("edges", wdev, lambda: wp.array(
            edges_np.astype(np.int32), dtype=wp.vec2i, device=wdev))
        wp.launch(
            draw.draw_capsules,
            (batch, num_segments),
            inputs=[warp_view(ends.contiguous()), warp_view(shown.to(torch.int32)), edges,
                    float(thickness) ** 2, int(math.ceil(0.5 * float(thickness)))],
            outputs=[warp_view(best)],
            device=wdev,
            record_tape=False,
        )
        # the pupils after every segment; the left one (k = 1) over the right, as the annotator
        wp.launch(
            draw.draw_squares,
            (batch, 2),
            inputs=[warp_view(corner.contiguous()), warp_view(pupil_shown.to(torch.int32)),
                    -(int(pupil_size) // 2), int(pupil_size), num_segments],
            outputs=[warp_view(best)],
            device=wdev,
            record_tape=False,
        )
    # label per drawing order: 0 for pixels nothing reached (best = -1)
    pupil_labels = len(CONTOUR_GROUPS) + 1 + np.arange(2)
    table = device_constant("labels", device, lambda: torch.from_numpy(
        np.concatenate([[0], colour_np, pupil_labels])).to(device))
    return table[best.long() + 1]


def draw_mediapipe_face(
    landmarks: torch.Tensor,
    visible: torch.Tensor | None,
    height: int = 512,
    width: int = 512,
    thickness: float = 2.0,
    pupil_size: int = 4,
) -> torch.Tensor:
    """The ControlNetMediaPipeFace conditioning image for each view.

    landmarks [B, N, 2] float pixels (x right, y down, pixel (r, c) covering [c, c+1) x [r, r+1)),
    N = 468 or 478 in MediaPipe's order; visible [B, N] bool (None: all), False for landmarks the
    head hides from that view. Returns [B, H, W, 3] float32 in [0, 1] on the landmarks' device,
    colours exactly ``palette() / 255`` (``(image * 255).round()`` gives the annotator's bytes).
    Draw at the resolution the guidance runs at (512 for SD 1.5): thickness is in pixels.
    """
    labels = draw_mediapipe_face_labels(landmarks, visible, height, width, thickness, pupil_size)
    colours = device_constant("palette", labels.device, lambda: torch.from_numpy(
        palette().astype(np.float32) / 255.0).to(labels.device))
    return colours[labels]


def landmark_visibility_from_depth(
    pixels: torch.Tensor,
    depth: torch.Tensor,
    depth_buffer: torch.Tensor,
    tolerance: float,
) -> torch.Tensor:
    """Which landmarks the head does not hide: a landmark is visible when it lies inside the image
    and its depth is at most the rendered depth at its pixel plus ``tolerance``.

    pixels [B, N, 2] float (x right, y down; pixel convention of ``draw_mediapipe_face``);
    depth [B, N] the landmarks' own depth; depth_buffer [B, H, W] (or [B, H, W, 1]) the rendered
    depth of the nearest surface, same convention (smaller is nearer; background pixels +inf).
    Returns visible [B, N] bool. ``tolerance`` absorbs the gap between a landmark on the surface
    and the interpolated depth of the triangle covering its pixel (e.g. 1e-2 of the head's size).
    """
    if depth_buffer.ndim == 4 and depth_buffer.shape[-1] == 1:
        depth_buffer = depth_buffer[..., 0]
    if pixels.ndim != 3 or pixels.shape[-1] != 2 or depth.shape != pixels.shape[:2]:
        raise ConditionInputError(
            f"pixels must be [B, N, 2] and depth [B, N], got {tuple(pixels.shape)} and "
            f"{tuple(depth.shape)}"
        )
    if depth_buffer.ndim != 3 or depth_buffer.shape[0] != pixels.shape[0]:
        raise ConditionInputError(
            f"depth_buffer must be [B, H, W] with B = {pixels.shape[0]}, got "
            f"{tuple(depth_buffer.shape)}"
        )
    batch, height, width = depth_buffer.shape
    inside = _in_image(pixels, height, width) & torch.isfinite(depth)
    col, row = _pixel_index(pixels, height, width).unbind(-1)
    flat = depth_buffer.reshape(batch, -1)
    surface = torch.gather(flat, 1, row * width + col)
    return inside & (depth <= surface + tolerance)
