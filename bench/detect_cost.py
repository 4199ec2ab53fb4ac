"""What one MediaPipe detection costs: shaded renders of the built-in head (the front and 20 and
40 degrees to each side) at 512² (``detect_mesh``'s fused views) and 320² (its sweep), each
detected twice after one start-up detection; the median, least and most milliseconds a
detection, and the render's milliseconds a view. With ``--fit-steps``, what mesh detection adds
to whole fits, measured: ``fit_mesh`` on the demo's character (or ``--target MESH``) at each
step count, as ``hew demo`` runs it (symmetrize on), its wall time and the detection's seconds
within it (``alignment_info["landmark_detection"]["seconds"]``), with the load average before
and after each fit.

    python bench/detect_cost.py [--fit-steps 150,300] [--target MESH] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hew import landmarks as LM  # noqa: E402
from hew.landmarks import detect as LM_detect  # noqa: E402
from hew.landmarks import mesh as LM_mesh  # noqa: E402
from hew.templates import get_template  # noqa: E402


def view_costs() -> dict:
    """Milliseconds per detection and per render at 512² and the sweep's resolution."""
    template = get_template("makehuman")
    v, f = template.vertices, template.faces
    cams, _ = LM_mesh._head_orbit(v, [0.0, 20.0, -20.0, 40.0, -40.0], 0.0)
    out = {}
    for res in (512, LM_detect.SWEEP_RESOLUTION):
        images, _ = LM.render_shaded(v, f, cams, res)
        LM.detect_image(images[0])  # MediaPipe's start-up, not counted
        times = []
        for _ in range(2):
            for im in images:
                start = time.perf_counter()
                LM.detect_image(im)
                times.append(time.perf_counter() - start)
        start = time.perf_counter()
        LM.render_shaded(v, f, cams, res)
        render = (time.perf_counter() - start) / len(images)
        out[res] = {"detect_ms_median": 1000 * float(np.median(times)),
                    "detect_ms_min": 1000 * min(times), "detect_ms_max": 1000 * max(times),
                    "runs": len(times), "render_ms": 1000 * render}
        print(f"{res}²: detection {1000 * np.median(times):.1f} ms median "
              f"({1000 * min(times):.1f}-{1000 * max(times):.1f}, {len(times)} runs); "
              f"render {1000 * render:.1f} ms a view (load {os.getloadavg()[0]:.1f})",
              flush=True)
    return out


def fit_costs(steps: list[int], target: str | None) -> list[dict]:
    """Whole fits at each step count: wall seconds and the detection's seconds within them."""
    from hew import fit

    template = get_template("makehuman")
    if target is None:
        from hew.run.demo import demo_character

        ch = demo_character(template)
        v, f = ch["vertices"], ch["faces"]
    else:
        import trimesh

        mesh = trimesh.load(target, process=False, force="mesh")
        v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    rows = []
    for n in steps:
        load0 = os.getloadavg()
        start = time.perf_counter()
        result = fit.fit_mesh(template, v, f, fit.FitConfig(steps=n, symmetrize=True),
                              progress=False)
        wall = time.perf_counter() - start
        det = result.alignment_info.get("landmark_detection", {})
        row = {"steps": n, "wall_seconds": wall, "detect_seconds": det.get("seconds"),
               "detector_runs": det.get("views_tried"), "optimisation_seconds": result.seconds,
               "load_before": list(load0), "load_after": list(os.getloadavg())}
        row["detect_share"] = (row["detect_seconds"] or 0.0) / wall
        rows.append(row)
        print(f"fit {n} steps: wall {wall:.1f} s, detection {row['detect_seconds']} s "
              f"({100 * row['detect_share']:.1f} %, {row['detector_runs']} detector runs), "
              f"optimisation {result.seconds:.1f} s; load {load0[0]:.1f} -> "
              f"{row['load_after'][0]:.1f}", flush=True)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--fit-steps", default="", help="step counts of whole fits, e.g. 150,300")
    p.add_argument("--target", help="a mesh to fit instead of the demo's character")
    p.add_argument("--json", help="write the measurements here")
    args = p.parse_args()
    report = {"views": view_costs()}
    steps = [int(x) for x in args.fit_steps.split(",") if x.strip()]
    if steps:
        report["fits"] = fit_costs(steps, args.target)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
