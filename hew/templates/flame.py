"""FLAME (the HeadEvolver paper's template) from a model file the user owns.

FLAME 2020's ``generic_model.pkl`` is a Python 2 pickle whose arrays are chumpy objects, and a
pickle can run arbitrary code when loaded. ``read_flame_pickle`` therefore uses a restricted
unpickler: it admits only numpy arrays/dtypes/scalars, scipy's sparse matrices and chumpy's
classes, the latter replaced by an inert stand-in whose stored array is read out (chumpy is not
needed). Anything else (``os.system``, ``builtins.eval``, ...) is refused with
``UnsafePickleError`` before it is called. FLAME 2023 files (plain numpy) load the same way.

Memory: scipy's sparse classes are never instantiated from the pickle's state (a BUILD would set
``indices`` / ``indptr`` that scipy's C++ kernels trust, so ``toarray()`` would write where the
file says): a stand-in records the state and the matrix is rebuilt from index arrays checked
with ``check_format(full_check=True)``. Every array the file asks for is bounded by
``MAX_ARRAY_BYTES`` before it is allocated (FLAME's largest, ``shapedirs`` [5023, 3, 400]
float64, is 48 MB), the whole file by ``MAX_TOTAL_BYTES``.

Eyeballs: FLAME's two eyeballs are separate closed components (its last 2 x 546 vertices).
``eyeballs=`` says what becomes of them:
- ``"accessories"`` (the default): taken out of the deformed head mesh and kept as the
  template's eye accessories (``hew.templates.accessories.eyeball_accessories``), as the
  MakeHuman eyes are: separate meshes that follow the avatar by a similarity fitted to their
  socket's vertices and turn about their centres by the eyeLook weights or an animation's eye
  angles, in the GLB, the viewer and the renders, and no part of the optimisation (the paper
  removes the eyeballs before optimising). The head keeps FLAME's vertex ids (the eyeballs come
  last), ``source_vertex`` / ``source_face`` record the map either way.
- ``"mesh"``: kept in the head mesh (vertex ids stay FLAME's, 3DMM correspondence and landmark
  embeddings stay valid; the Poisson solver fixes each component's mean), labelled part
  ``eyeballs``, deformed with the head.
- ``"remove"`` (or ``remove_eyeballs=True``): dropped.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from hew.mesh.validate import connected_components, remove_faces, remove_unreferenced_vertices
from hew.templates.base import HeadTemplate, Landmarks, Skin, TemplateError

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


# What a FLAME file can hold: its largest array (shapedirs [5023, 3, 400] float64) is 48 MB, all
# of FLAME 2020 about 100 MB. A crafted file can ask for far more than its own size (an empty
# array of any shape, a sparse matrix whose dense form is huge): refuse before allocating.
MAX_ARRAY_BYTES = 1 << 28  # 256 MiB
MAX_TOTAL_BYTES = 1 << 30  # 1 GiB


class _SparseStandIn:
    """Records the pickled state of a scipy sparse matrix; ``matrix()`` rebuilds it checked."""

    format = ""

    def __init__(self, *args, **kwargs) -> None:
        self._state = None

    def __setstate__(self, state) -> None:
        self._state = state

    def matrix(self):
        """The scipy matrix, rebuilt from validated index arrays (TemplateError otherwise)."""
        import scipy.sparse as sp

        state = self._state
        if isinstance(state, tuple) and len(state) == 2:  # (state, slotstate)
            state = state[0]
        if not isinstance(state, dict):
            raise TemplateError(f"a {self.format} sparse matrix in the FLAME file has no state")
        what = f"a {self.format} sparse matrix in the FLAME file"
        shape = state.get("_shape", state.get("shape"))
        if (not isinstance(shape, tuple) or len(shape) != 2
                or not all(isinstance(n, (int, np.integer)) and n >= 0 for n in shape)):
            raise TemplateError(f"{what}: shape must be two non-negative integers, got {shape!r}")
        rows, cols = int(shape[0]), int(shape[1])
        if rows * cols * 8 > MAX_ARRAY_BYTES:
            raise TemplateError(f"{what}: shape {rows}x{cols} is larger than a FLAME model's "
                                f"({MAX_ARRAY_BYTES >> 20} MiB dense); the file is damaged")

        def arr(key: str, integer: bool, a=None) -> np.ndarray:
            a = state.get(key) if a is None else a
            ok = isinstance(a, np.ndarray) and a.ndim == 1 and (
                np.issubdtype(a.dtype, np.integer) if integer
                else np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_)
            if not ok:
                raise TemplateError(f"{what}: {key!r} must be a 1-D "
                                    f"{'integer' if integer else 'numeric'} array")
            return a

        data = arr("data", False)
        try:
            if self.format in ("csr", "csc"):
                cls = sp.csr_matrix if self.format == "csr" else sp.csc_matrix
                m = cls((data, arr("indices", True), arr("indptr", True)), shape=(rows, cols))
                m.check_format(full_check=True)  # indices in range, indptr monotonic
            else:
                coords = state.get("coords")
                row, col = coords if isinstance(coords, tuple) and len(coords) == 2 else (
                    state.get("row"), state.get("col"))
                row, col = arr("row", True, row), arr("col", True, col)
                if len(row) != len(data) or len(col) != len(data):
                    raise ValueError("row, col and data differ in length")
                if len(data) and (row.min() < 0 or row.max() >= rows
                                  or col.min() < 0 or col.max() >= cols):
                    raise ValueError("row or column index out of range")
                m = sp.coo_matrix((data, (row, col)), shape=(rows, cols))
        except ValueError as exc:
            raise TemplateError(f"{what}: invalid index arrays ({exc}); the file is damaged "
                                "or malicious") from exc
        return m


def _sparse_class(name: str):
    return type(name, (_SparseStandIn,), {"format": name[:3]})


class _NdarrayRef:
    """Stands for ``numpy.ndarray`` in a pickle: ``_reconstruct`` takes it as its subtype, but
    calling it (``ndarray(shape)``, an unbounded allocation) is refused."""

    def __new__(cls, *args, **kwargs):
        raise UnsafePickleError("refused to call numpy.ndarray from the FLAME file")


def _allowed_class(cls) -> bool:
    if not isinstance(cls, type):
        return False
    return issubclass(cls, (_ChumpyStandIn, _SparseStandIn))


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
    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._allocated = 0

    def _bounded_reconstruct(self, subtype, shape, dtype):
        """numpy's ``_reconstruct`` (allocates ``shape`` of ``dtype``) after a size check."""
        if subtype is not _NdarrayRef:
            raise UnsafePickleError(f"refused to reconstruct an array of type {subtype!r}")
        if isinstance(shape, (int, np.integer)):
            shape = (shape,)
        if not isinstance(shape, tuple) or not all(
                isinstance(n, (int, np.integer)) and n >= 0 for n in shape):
            raise UnsafePickleError(f"refused an array shape {shape!r} in the FLAME file")
        try:
            dt = np.dtype(dtype)
        except TypeError as exc:
            raise UnsafePickleError(f"refused an array dtype {dtype!r} in the FLAME file") from exc
        size = int(np.prod(shape, dtype=object)) * max(dt.itemsize, 1)
        self._allocated += size
        if size > MAX_ARRAY_BYTES or self._allocated > MAX_TOTAL_BYTES:
            raise TemplateError(f"the FLAME file asks for an array of shape {shape} ({dt}, "
                                f"{size / 2**30:.3g} GiB), more than a FLAME model holds; the "
                                "file is damaged or malicious")
        # what numpy's _reconstruct does; the array's data then comes from its BUILD, whose
        # size numpy checks against the shape
        return np.ndarray(shape, dt)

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
                if name == "ndarray":
                    return _NdarrayRef
                if name == "_reconstruct":
                    return self._bounded_reconstruct
                return super().find_class(module, name)
        if module.startswith("scipy.sparse") and name in _SCIPY_SPARSE:
            return _sparse_class(name)
        raise UnsafePickleError(
            f"refused to load '{module}.{name}' from the FLAME file: only numpy, scipy.sparse and "
            "chumpy arrays are allowed (the file may be damaged or malicious)"
        )


def read_flame_pickle(path: str | Path) -> dict[str, object]:
    """Read a FLAME ``.pkl`` safely; chumpy arrays come back as numpy arrays."""
    from hew.mesh.io import input_file

    path = input_file(path, "FLAME model")
    with open(path, "rb") as fh:
        try:
            data = _FlameUnpickler(fh, encoding="latin1").load()
        except TemplateError as exc:  # refused by the unpickler: say which file
            raise type(exc)(f"{path}: {exc}") from exc
        except Exception as exc:
            raise TemplateError(f"{path}: not a readable FLAME pickle ({exc})") from exc
    if not isinstance(data, dict):
        raise TemplateError(f"{path}: a FLAME model pickle holds a dict, got {type(data).__name__}")
    try:
        return {k: _plain(v) for k, v in data.items()}
    except TemplateError as exc:
        raise TemplateError(f"{path}: {exc}") from exc


def _plain(value):
    """A loaded value with the stand-ins replaced: chumpy -> its array, sparse -> checked scipy."""
    if isinstance(value, _ChumpyStandIn):
        value = value.array()
    if isinstance(value, _SparseStandIn):
        value = value.matrix()
    return value


def _flame_array(data: dict, key: str, path, ndim: int, kind: str) -> np.ndarray:
    """``data[key]`` as a float64 (kind "f") or int64 (kind "i") array of ``ndim`` dimensions;
    TemplateError naming the key otherwise (a FLAME file's arrays are numeric)."""
    value = data[key]
    a = value if isinstance(value, np.ndarray) else None
    if a is None or a.ndim != ndim or not (np.issubdtype(a.dtype, np.integer) or (
            kind == "f" and np.issubdtype(a.dtype, np.floating))):
        got = (f"a {a.ndim}-D {a.dtype} array" if a is not None else type(value).__name__)
        raise TemplateError(f"{path}: {key!r} must be a {ndim}-D "
                            f"{'numeric' if kind == 'f' else 'integer'} array, got {got}; "
                            "not a FLAME model file")
    if kind == "f":
        a = a.astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise TemplateError(f"{path}: {key!r} has non-finite values")
        return a
    return a.astype(np.int64)


def read_landmark_embedding(path: str | Path) -> Landmarks:
    """FLAME's MediaPipe landmark embedding (``mediapipe_landmark_embedding.npz``: arrays
    ``lmk_face_idx [L]``, ``lmk_b_coords [L,3]``, ``landmark_indices [L]``)."""
    from hew.mesh.io import input_file

    with np.load(input_file(path, "landmark embedding (.npz)"), allow_pickle=False) as z:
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
    eyeballs: str = "accessories",
) -> HeadTemplate:
    """A FLAME model file as a HeadTemplate (metres, +y up, face along +z).

    Blendshapes ``shape000..`` and ``expression000..`` (offsets per unit coefficient) from
    ``shapedirs`` (FLAME 2020: 300 shape then 100 expression; ``num_*`` limits them); skin from
    ``weights``, ``J_regressor`` and ``kintree_table``; landmarks from the embedding file if
    given; UVs from FLAME's ``head_template.obj`` if given as ``uv_obj``; the eyeballs as
    ``eyeballs`` says (``"accessories"``, ``"mesh"`` or ``"remove"``; see the module docstring).
    """
    import scipy.sparse as sp

    if eyeballs not in EYEBALL_MODES:
        raise TemplateError(f"eyeballs={eyeballs!r}: give one of {', '.join(EYEBALL_MODES)}")
    if remove_eyeballs:
        eyeballs = "remove"

    data = read_flame_pickle(path)
    for key in ("v_template", "f", "shapedirs"):
        if key not in data:
            raise TemplateError(f"{path}: not a FLAME model (no {key!r})")
    v = _flame_array(data, "v_template", path, 2, "f")
    f = _flame_array(data, "f", path, 2, "i")
    shapedirs = _flame_array(data, "shapedirs", path, 3, "f")
    if v.shape[1] != 3 or len(v) == 0:
        raise TemplateError(f"{path}: v_template must be [V,3], got {v.shape}")
    if f.shape[1] != 3 or len(f) == 0 or f.min() < 0 or f.max() >= len(v):
        raise TemplateError(f"{path}: f must be [F,3] vertex indices in [0, {len(v)}), got shape "
                            f"{f.shape}" + (f", range [{f.min()}, {f.max()}]" if f.size else ""))
    if shapedirs.shape[:2] != v.shape:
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
        # a sparse matrix's shape was bounded when it was rebuilt (read_flame_pickle)
        reg = reg.toarray() if sp.issparse(reg) else _flame_array(data, "J_regressor", path, 2, "f")
        weights = _flame_array(data, "weights", path, 2, "f")
        kintree = _flame_array(data, "kintree_table", path, 2, "i")
        if (reg.shape[1] != len(v) or weights.shape[0] != len(v)
                or weights.shape[1] != reg.shape[0] or kintree.shape != (2, reg.shape[0])):
            raise TemplateError(f"{path}: the skin's shapes disagree: J_regressor {reg.shape}, "
                                f"weights {weights.shape}, kintree_table {kintree.shape} for "
                                f"{len(v)} vertices (need [J,V], [V,J], [2,J])")
        joints = reg @ v
        parents = kintree[0]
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
        from hew.mesh.io import read_obj

        obj = read_obj(uv_obj)
        if obj["uv"] is None or len(obj["faces"]) != len(f) or not np.array_equal(obj["faces"], f):
            raise TemplateError(f"{uv_obj}: its faces do not match the FLAME model's")
        uv, uv_faces = obj["uv"], obj["uv_faces"]

    source_vertex = np.arange(len(v))
    source_face = np.arange(len(f))
    eye_meshes = []
    if eyeballs == "accessories" and eyeball_faces.any():
        eye_meshes = _components(v, f, comp, sorted(set(comp[f[eyeball_faces, 0]].tolist())))
    if eyeballs != "mesh" and eyeball_faces.any():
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

    accessories = []
    if eye_meshes:
        from hew.templates.accessories import eyeball_accessories

        try:
            accessories = eyeball_accessories(v, eye_meshes)
        except TemplateError as exc:
            raise TemplateError(f"{path}: {exc}; load it with eyeballs='mesh' (kept in the "
                                "head mesh) or 'remove'") from exc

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
            "eyeballs": {"accessories": "accessories", "mesh": "kept",
                         "remove": "removed"}[eyeballs],
        },
        accessories=accessories,
    )


EYEBALL_MODES = ("accessories", "mesh", "remove")


def _components(v: np.ndarray, f: np.ndarray, comp: np.ndarray, which: list[int]
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(vertices [N,3], faces [M,3])`` of each of the connected components ``which``
    (``comp`` [V]: each vertex's component), renumbered from 0."""
    out = []
    for c in which:
        ids = np.flatnonzero(comp == c)
        remap = np.full(len(v), -1, np.int64)
        remap[ids] = np.arange(len(ids))
        out.append((v[ids], remap[f[comp[f[:, 0]] == c]]))
    return out
