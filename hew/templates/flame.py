"""FLAME (the HeadEvolver paper's template) from a model file the user owns.

FLAME 2020's ``generic_model.pkl`` is a Python 2 pickle whose arrays are chumpy objects, and a
pickle can run arbitrary code when loaded. ``read_flame_pickle`` therefore uses a restricted
unpickler: it admits only numpy arrays/dtypes/scalars, scipy's sparse matrices and chumpy's
classes, the latter replaced by an inert stand-in whose stored array is read out (chumpy is not
needed). Anything else (``os.system``, ``builtins.eval``, ...) is refused with
``UnsafePickleError`` before it is called. FLAME 2023 files (plain numpy) load the same way.

Eyeballs: FLAME's two eyeballs are separate closed components. By default they are kept (vertex
ids stay FLAME's, so 3DMM correspondence and landmark embeddings stay valid; the Poisson solver
fixes each component's mean) and labelled part ``eyeballs``; ``remove_eyeballs=True`` drops them
and records the index map in ``source_vertex`` / ``source_face``.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from hew.templates.base import HeadTemplate, Landmarks, Skin, TemplateError
from hew.validate import connected_components, remove_faces, remove_unreferenced_vertices

__all__ = ["UnsafePickleError", "load_flame", "read_flame_pickle", "read_landmark_embedding"]


class UnsafePickleError(TemplateError):
    """A pickle that asks for a class or function outside the FLAME whitelist."""


class _ChumpyStandIn:
    """Holds the state of a chumpy object (``Ch``, ``Select``, ...) without running chumpy."""

    def __init__(self, *args, **kwargs) -> None:
        self._args = args

    def __setstate__(self, state) -> None:
        self._state = state

    def array(self) -> np.ndarray:
        state = getattr(self, "_state", None)
        if isinstance(state, dict):
            for key in ("x", "a", "_x"):
                value = state.get(key)
                if isinstance(value, np.ndarray):
                    return value
                if isinstance(value, _ChumpyStandIn):
                    return value.array()
        raise TemplateError("a chumpy object in the FLAME file holds no array (x)")


def _chumpy_class(name: str):
    return type(name, (_ChumpyStandIn,), {})


def _allowed_class(cls) -> bool:
    import scipy.sparse as sp

    if not isinstance(cls, type):
        return False
    return issubclass(cls, _ChumpyStandIn) or cls in {getattr(sp, n) for n in _SCIPY_SPARSE}


def _reconstructor(cls, base, state=None):
    """``copy_reg._reconstructor`` (protocol 0/1 pickles) limited to the admitted classes."""
    if not _allowed_class(cls) or base is not object:
        raise UnsafePickleError(f"refused to reconstruct {cls!r} from base {base!r}")
    return cls.__new__(cls)


def _newobj(cls, *args):
    """``copyreg.__newobj__`` (protocol 2 pickles) limited to the admitted classes."""
    if not _allowed_class(cls):
        raise UnsafePickleError(f"refused to create {cls!r}")
    return cls.__new__(cls)


_NUMPY_ALLOWED = {
    "_reconstruct", "scalar", "ndarray", "dtype", "_frombuffer", "frombuffer",
}  # fmt: skip
# Inert constructors that pickles of plain containers use.
_BUILTINS_ALLOWED = {"object": object, "set": set, "frozenset": frozenset, "slice": slice}


def _latin1_bytes(text, encoding="latin1"):
    """``_codecs.encode`` as Python 3 pickles use it for bytes (protocol < 3): str -> bytes only."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise UnsafePickleError("refused a _codecs.encode call that is not str -> latin1 bytes")
    return text.encode("latin1")


_SCIPY_SPARSE = {"csc_matrix", "csr_matrix", "coo_matrix", "csc_array", "csr_array", "coo_array"}


class _FlameUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if module.startswith("chumpy"):
            return _chumpy_class(name)
        if module in ("copy_reg", "copyreg") and name == "_reconstructor":
            return _reconstructor
        if module in ("copy_reg", "copyreg") and name == "__newobj__":
            return _newobj
        if module in ("__builtin__", "builtins") and name in _BUILTINS_ALLOWED:
            return _BUILTINS_ALLOWED[name]
        if module == "_codecs" and name == "encode":
            return _latin1_bytes
        if (module.startswith("numpy.") or module == "numpy") and name in _NUMPY_ALLOWED:
            if module in ("numpy", "numpy.core.multiarray", "numpy._core.multiarray",
                          "numpy.core.numeric", "numpy._core.numeric"):  # fmt: skip
                return super().find_class(module, name)
        if module.startswith("scipy.sparse") and name in _SCIPY_SPARSE:
            import scipy.sparse as sp

            return getattr(sp, name)
        raise UnsafePickleError(
            f"refused to load '{module}.{name}' from the FLAME file: only numpy, scipy.sparse and "
            "chumpy arrays are allowed (the file may be damaged or malicious)"
        )


def read_flame_pickle(path: str | Path) -> dict[str, object]:
    """Read a FLAME ``.pkl`` safely; chumpy arrays come back as numpy arrays."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no FLAME model at {path}")
    with open(path, "rb") as fh:
        try:
            data = _FlameUnpickler(fh, encoding="latin1").load()
        except UnsafePickleError:
            raise
        except Exception as exc:
            raise TemplateError(f"{path}: not a readable FLAME pickle ({exc})") from exc
    if not isinstance(data, dict):
        raise TemplateError(f"{path}: a FLAME model pickle holds a dict, got {type(data).__name__}")
    return {k: (v.array() if isinstance(v, _ChumpyStandIn) else v) for k, v in data.items()}


def read_landmark_embedding(path: str | Path) -> Landmarks:
    """FLAME's MediaPipe landmark embedding (``mediapipe_landmark_embedding.npz``: arrays
    ``lmk_face_idx [L]``, ``lmk_b_coords [L,3]``, ``landmark_indices [L]``)."""
    with np.load(path, allow_pickle=False) as z:
        missing = {"lmk_face_idx", "lmk_b_coords", "landmark_indices"} - set(z.files)
        if missing:
            raise TemplateError(f"{path}: landmark embedding lacks {sorted(missing)}")
        return Landmarks(z["landmark_indices"], z["lmk_face_idx"], z["lmk_b_coords"])


def _mirror_by_reflection(vertices: np.ndarray, tol: float) -> np.ndarray:
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(vertices).query(vertices * [-1.0, 1.0, 1.0])
    mirror = np.where(dist <= tol, idx, -1)
    ok = mirror >= 0
    ok[ok] = mirror[mirror[ok]] == np.flatnonzero(ok)  # keep only consistent pairs
    return np.where(ok, mirror, -1).astype(np.int32)


def load_flame(
    path: str | Path,
    *,
    landmark_embedding: str | Path | None = None,
    num_shape: int | None = None,
    num_expression: int | None = None,
    remove_eyeballs: bool = False,
    uv_obj: str | Path | None = None,
) -> HeadTemplate:
    """A FLAME model file as a HeadTemplate (metres, +y up, face along +z).

    Blendshapes ``shape000..`` and ``expression000..`` (offsets per unit coefficient) from
    ``shapedirs`` (FLAME 2020: 300 shape then 100 expression; ``num_*`` limits them); skin from
    ``weights``, ``J_regressor`` and ``kintree_table``; landmarks from the embedding file if
    given; UVs from FLAME's ``head_template.obj`` if given as ``uv_obj``.
    """
    import scipy.sparse as sp

    data = read_flame_pickle(path)
    for key in ("v_template", "f", "shapedirs"):
        if key not in data:
            raise TemplateError(f"{path}: not a FLAME model (no {key!r})")
    v = np.asarray(data["v_template"], dtype=np.float64)
    f = np.asarray(data["f"], dtype=np.int64)
    shapedirs = np.asarray(data["shapedirs"], dtype=np.float64)
    if shapedirs.ndim != 3 or shapedirs.shape[:2] != v.shape:
        raise TemplateError(f"{path}: shapedirs must be [V,3,K], got {shapedirs.shape}")
    total = shapedirs.shape[2]
    n_expr_file = 100 if total >= 400 else max(total - 300, 0)
    n_shape_file = total - n_expr_file
    ns = n_shape_file if num_shape is None else min(num_shape, n_shape_file)
    ne = n_expr_file if num_expression is None else min(num_expression, n_expr_file)
    blendshapes = {f"shape{i:03d}": shapedirs[:, :, i] for i in range(ns)}
    blendshapes.update({f"expression{i:03d}": shapedirs[:, :, n_shape_file + i] for i in range(ne)})

    skin = None
    if all(k in data for k in ("weights", "J_regressor", "kintree_table")):
        reg = data["J_regressor"]
        reg = reg.toarray() if sp.issparse(reg) else np.asarray(reg, dtype=np.float64)
        joints = reg @ v
        weights = np.asarray(data["weights"], dtype=np.float64)
        parents = np.asarray(data["kintree_table"])[0].astype(np.int64)
        parents = np.where((parents < 0) | (parents >= len(joints)), -1, parents)
        names = ["global", "neck", "jaw", "eye_left", "eye_right"]
        names = names if len(joints) == 5 else [f"joint{i}" for i in range(len(joints))]
        order = np.argsort(-weights, axis=1)[:, :4]
        w = np.take_along_axis(weights, order, 1)
        w = w / np.maximum(w.sum(1, keepdims=True), 1e-300)
        skin = Skin(names, parents, joints, order, w)

    count, comp = connected_components(f, len(v))
    sizes = np.bincount(comp, minlength=count)
    main_part = int(np.argmax(sizes))
    eyeball_faces = comp[f[:, 0]] != main_part
    part_of_face = eyeball_faces.astype(np.int32)
    part_names = ["head", "eyeballs"]
    landmarks = read_landmark_embedding(landmark_embedding) if landmark_embedding else None

    uv = uv_faces = None
    if uv_obj is not None:
        from hew.io import read_obj

        obj = read_obj(uv_obj)
        if obj["uv"] is None or len(obj["faces"]) != len(f) or not np.array_equal(obj["faces"], f):
            raise TemplateError(f"{uv_obj}: its faces do not match the FLAME model's")
        uv, uv_faces = obj["uv"], obj["uv_faces"]

    source_vertex = np.arange(len(v))
    source_face = np.arange(len(f))
    if remove_eyeballs and eyeball_faces.any():
        f_kept, kept = remove_faces(f, np.flatnonzero(eyeball_faces))
        v_new, f_new, old_to_new, new_to_old = remove_unreferenced_vertices(v, f_kept)
        if landmarks is not None:
            on_kept = np.isin(landmarks.faces, kept)
            new_face = np.full(len(f), -1)
            new_face[kept] = np.arange(len(kept))
            landmarks = Landmarks(landmarks.ids[on_kept], new_face[landmarks.faces[on_kept]],
                                  landmarks.barycentric[on_kept])  # fmt: skip
        blendshapes = {k: b[new_to_old] for k, b in blendshapes.items()}
        if skin is not None:
            joints, weights = skin.vertex_joints[new_to_old], skin.vertex_weights[new_to_old]
            skin = Skin(skin.joint_names, skin.parents, skin.joint_positions, joints, weights)
        if uv_faces is not None:
            uv_faces = uv_faces[kept]
        v, f, source_vertex, source_face = v_new, f_new, new_to_old, kept
        part_of_face = np.zeros(len(f), dtype=np.int32)
        part_names = ["head"]

    scale = float(np.linalg.norm(v.max(0) - v.min(0)))
    return HeadTemplate(
        name=Path(path).stem,
        vertices=v,
        faces=f,
        uv=uv,
        uv_faces=uv_faces,
        landmarks=landmarks,
        part_of_face=part_of_face,
        part_names=part_names,
        mirror=_mirror_by_reflection(v, 1e-5 * scale),
        blendshapes=blendshapes,
        skin=skin,
        units="m",
        up_axis="+y",
        front_axis="+z",
        source_vertex=source_vertex,
        source_face=source_face,
        metadata={
            "source": f"FLAME model {path}",
            "eyeballs": "removed" if remove_eyeballs else "kept",
        },
    )
