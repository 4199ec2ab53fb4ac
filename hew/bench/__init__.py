"""``hew bench``: the benchmarked problem, the product's geometry step and the reference
(``iteration``), timers (``timing``) and the report (``report``, ``config``).
"""

from hew.bench.config import (
    BenchConfig,
    BenchError,
)
from hew.bench.iteration import (
    BenchProblem,
    FixedGuidance,
    ReferenceIteration,
    build_problem,
    generate_step,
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
    "FixedGuidance",
    "ReferenceIteration",
    "bench_command",
    "build_problem",
    "device_busy_ms",
    "format_table",
    "generate_step",
    "kernel_times_us",
    "run_bench",
    "template_jacobians",
]
