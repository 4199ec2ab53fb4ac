"""Prepare the real head meshes of other topology that ``bench/scan_poses.py`` fits: read each
source file, cut where noted, decimate to about 30,000 triangles (libigl's ``decimate``, as
``hew.run.demo`` does) and write ``NAME.obj`` into ``--out``. The meshes are third-party data and
stay out of the repository; this script records where each comes from.

    python bench/scan_meshes.py --sources DIR --out /tmp/si/scans

``DIR`` holds the source files named below (fetch them from the URLs; the common-3d-test-models
and odedstein/meshes files are plain OBJ in git, the large ones through Git LFS or zip parts).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

# name: (source file, where it comes from, its licence or provenance, cut: keep the faces whose
# vertices all lie above this fraction of the height along +y, or None)
SOURCES = {
    "igea": ("igea.obj", "https://github.com/alecjacobson/common-3d-test-models/blob/master/"
             "data/igea.obj", "Cyberware scan of a bust (no licence stated)", None),
    "nefertiti": ("nefertiti.obj", "https://github.com/alecjacobson/common-3d-test-models/blob/"
                  "master/data/nefertiti.obj", "Berlin Egyptian Museum scan, "
                  "https://www.thingiverse.com/thing:3974391", None),
    # the ogre is a whole body: only the head above the neck is kept (y above 83.7 % of its
    # height, 26.8 of 32.0 units)
    "ogre_head": ("ogre.obj", "https://github.com/alecjacobson/common-3d-test-models/blob/master/"
                  "data/ogre.obj", "Kiaran Ritchie (a sculpt)", 0.837),
    "max_planck": ("max-planck.obj", "https://github.com/fprotais/Mesh_optimization/blob/"
                   "e2aaad25310dd53d8c84fc9f531345cda96a2ad9/data/max-planck.obj",
                   "MPI scan of a bust, https://gfx.cs.princeton.edu/proj/sugcon/models/",
                   None),
    "demosthenes": ("demosthenes-low-res.obj", "https://github.com/odedstein/meshes/tree/"
                    "835213277571d625722d25880c9c3010c6f45a5a/objects/demosthenes",
                    "ryanfb's Louvre photoscan, CC BY 4.0", None),
}
FACES = 30000


def read_source(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices [V, 3] and triangles [F, 3] of a source OBJ (one mesh, no processing)."""
    import trimesh

    mesh = trimesh.load(path, process=False, force="mesh")
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def cut_above(v: np.ndarray, f: np.ndarray, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """The faces whose vertices all lie above ``fraction`` of the height along +y."""
    lo, hi = v[:, 1].min(), v[:, 1].max()
    keep = (v[f, 1] >= lo + fraction * (hi - lo)).all(1)
    f = f[keep]
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def decimate(v: np.ndarray, f: np.ndarray, faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Edge-collapse decimation to about ``faces`` triangles (unchanged when already fewer)."""
    import igl

    if len(f) <= faces:
        return v, f
    out = igl.decimate(np.asfortranarray(v), np.asfortranarray(f.astype(np.int32)), faces)
    return np.asarray(out[-4], np.float64), np.asarray(out[-3], np.int64)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sources", required=True, help="folder with the source files")
    p.add_argument("--out", required=True, help="where NAME.obj is written")
    p.add_argument("--faces", type=int, default=FACES)
    args = p.parse_args()
    import trimesh

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, (file, url, note, cut) in SOURCES.items():
        src = Path(args.sources) / file
        if not src.is_file():
            print(f"{name}: {src} missing (from {url})")
            continue
        v, f = read_source(src)
        if cut is not None:
            v, f = cut_above(v, f, cut)
        v, f = decimate(v, f, args.faces)
        trimesh.Trimesh(v, f, process=False).export(out / f"{name}.obj")
        print(f"{name}: {len(v)} vertices, {len(f)} faces from {url} ({note})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
