"""What one MediaPipe detection costs: shaded renders of the built-in head (the front and 20 and
40 degrees to each side) at 512² (``detect_mesh``'s fused views) and 320² (its sweep), each
detected twice after one start-up detection; the median, least and most milliseconds a
detection, and the render's milliseconds a view.

    python bench/detect_cost.py
"""

from __future__ import annotations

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


def main() -> int:
    template = get_template("makehuman")
    v, f = template.vertices, template.faces
    cams, _ = LM_mesh._head_orbit(v, [0.0, 20.0, -20.0, 40.0, -40.0], 0.0)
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
        print(f"{res}²: detection {1000 * np.median(times):.1f} ms median "
              f"({1000 * min(times):.1f}-{1000 * max(times):.1f}, {len(times)} runs); "
              f"render {1000 * render:.1f} ms a view")
    return 0


if __name__ == "__main__":
    sys.exit(main())
