"""``hew bench``: the benchmarked problem and iterations (``iteration``), timers (``timing``) and
the report (``report``, ``config``).
"""

from hew.bench.config import (
    STAGE_LABELS,
    STAGES,
    BenchConfig,
    BenchError,
)
from hew.bench.iteration import (
    BenchProblem,
    HewIteration,
    ReferenceIteration,
    build_problem,
    template_jacobians,
)
from hew.bench.report import (
    bench_command,
    format_table,
    run_bench,
)
from hew.bench.timing import (
    device_busy_ms,
    kernel_times_us,
)

__all__ = [
    "BenchConfig",
    "BenchError",
    "BenchProblem",
    "HewIteration",
    "ReferenceIteration",
    "STAGES",
    "STAGE_LABELS",
    "bench_command",
    "build_problem",
    "device_busy_ms",
    "format_table",
    "kernel_times_us",
    "run_bench",
    "template_jacobians",
]
