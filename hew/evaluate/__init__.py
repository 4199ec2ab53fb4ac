"""``hew eval``: a mesh's quality against its template (``report``) and landmark drift
(``drift``).
"""

from hew.evaluate.drift import (
    landmark_drift,
    landmark_error,
    landmark_positions,
)
from hew.evaluate.report import (
    evaluate_mesh,
    format_eval_table,
)

__all__ = [
    "evaluate_mesh",
    "format_eval_table",
    "landmark_drift",
    "landmark_error",
    "landmark_positions",
]
