"""Look at runs side by side in the browser, from Python: the built-in template beside one or
more run folders (or mesh files), a few blendshapes set from code, then the sliders are yours.

    python examples/view_runs.py demo/                       # template | demo avatar
    python examples/view_runs.py demo/ fitted/ --pose smile  # several runs, smiling
    python examples/view_runs.py --port 8090                 # the template alone

The same as ``hew view DIR_OR_MESH ...`` (which prints the URL and stops on Ctrl-C), with the
viewer's objects at hand: ``hew.view.load_source`` reads a run folder or mesh into a
``ViewMesh`` (glTF vertices, faces, UVs, texture, morph targets, parts, landmarks, metrics), and
``Viewer`` serves them with viser on 127.0.0.1 (its client ships in its wheel: offline).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from hew.mesh.io import export_template
from hew.templates import get_template
from hew.view import Viewer, load_source

POSES = {
    "neutral": {},
    "smile": {"mouthSmileLeft": 0.8, "mouthSmileRight": 0.8, "cheekSquintLeft": 0.3,
              "cheekSquintRight": 0.3},
    "surprise": {"jawOpen": 0.5, "browInnerUp": 0.9, "eyeWideLeft": 0.7, "eyeWideRight": 0.7},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="*", help="run folders or mesh files to show beside the "
                    "template")
    ap.add_argument("--pose", choices=sorted(POSES), default="neutral",
                    help="blendshape weights to start from")
    ap.add_argument("--port", type=int, default=8080)
    args = ap.parse_args()

    # the template as `hew template makehuman --out` writes it: GLB with its 52 ARKit morph
    # targets, parts and landmarks beside it
    folder = Path(tempfile.mkdtemp(prefix="hew-view-"))
    export_template(get_template("makehuman"), folder / "template.glb")
    sources = [load_source(folder / "template.glb")] + [load_source(r) for r in args.runs]

    viewer = Viewer(sources, port=args.port)
    for name, weight in POSES[args.pose].items():
        if name in viewer.sliders:
            viewer.sliders[name].value = weight  # moves the slider and poses every source
    print(f"open {viewer.url}  (Ctrl-C to stop)")
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()


if __name__ == "__main__":
    main()
