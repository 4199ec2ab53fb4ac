"""``hew batch JOBS --out DIR``: many runs at once on Ray (PyPI ``ray``, the ``batch`` extra).

A job is one single command (``generate``, ``fit``, ``edit`` or ``texture``) written as a
mapping of that command's options (``{kind: fit, target: scan.ply, steps: 300}``). Each job is
turned into the command's own argument list and run by the command's own handler in a Ray
worker (one Ray task per job), so its settings, config and run folder are exactly the single
command's: ``DIR/<name>`` with ``<out>.partial`` staging and ``hew_run.json`` written last
(:mod:`hew.run.outputs`). A rerun skips finished runs and resumes generate runs from their
checkpoints; a failed attempt is retried (``--retries``), and the batch exits non-zero at the
end only, after every job had its chance, with ``summary.csv`` and ``summary.json`` in DIR.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from hew.errors import HewError

__all__ = ["BatchError", "Job", "KINDS", "read_jobs", "job_argv", "run_batch"]

KINDS = ("generate", "fit", "edit", "texture")
# Set by the batch for every job (each job's run folder is DIR/<name>; a rerun decides resume).
RESERVED = ("out", "force", "resume", "quiet")
# Options naming files: made absolute on the driver, since Ray workers need not share its cwd.
PATH_OPTIONS = ("target", "target_images", "target_landmarks", "template", "avatar", "config")
POSITIONAL = {"generate": "prompt", "edit": "avatar", "texture": "avatar"}
SUMMARY_FIELDS = ("job", "kind", "status", "attempts", "wall_seconds", "device", "out",
                  "chamfer_relative", "normal_consistency", "silhouette_iou",
                  "self_intersection_ratio", "landmark_error_relative", "landmark_drift_relative",
                  "face_check", "error", "worker", "guidance_loads")


class BatchError(HewError, ValueError):
    """A jobs file or batch option that cannot be run as given (the CLI shows the message)."""


@dataclass
class Job:
    """One line of a jobs file: ``kind`` (a command), its run folder's ``name`` and the
    command's ``options`` (option names with ``_`` or ``-``; ``True`` for a flag)."""

    name: str
    kind: str
    options: dict = field(default_factory=dict)
    where: str = ""  # "jobs.yaml, job 3": for messages


def _read_rows(path: Path) -> list[tuple[str, object]]:
    """(where, row) for each job in a YAML list, a CSV with a header, or JSON lines."""
    suffix = path.suffix.lower()
    text = path.read_text(encoding="utf-8-sig")
    if suffix in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise BatchError(f"{path}: not valid YAML ({exc})") from exc
        if isinstance(data, dict) and "jobs" in data:
            data = data["jobs"]
        if not isinstance(data, list):
            raise BatchError(f"{path}: must hold a list of jobs (or {{jobs: [...]}}), each "
                             "a mapping such as {kind: fit, target: scan.ply}")
        return [(f"{path}, job {i + 1}", row) for i, row in enumerate(data)]
    if suffix == ".csv":
        reader = csv.DictReader(io.StringIO(text))
        if not reader.fieldnames or "kind" not in reader.fieldnames:
            raise BatchError(f"{path}: the CSV needs a header row with a 'kind' column (and one "
                             "column per option, e.g. kind,name,target,steps)")
        # empty cells are options not given; YAML reads each cell, so 5 is a number, true a flag
        import yaml

        rows = []
        for i, row in enumerate(reader):
            where = f"{path}, line {i + 2}"
            if None in row:
                raise BatchError(f"{where}: more cells than the header has columns")
            rows.append((where, {k: yaml.safe_load(v) for k, v in row.items()
                                 if v is not None and v.strip() != ""}))
        return rows
    if suffix in (".jsonl", ".ndjson"):
        rows = []
        for i, line in enumerate(text.splitlines()):
            if line.strip():
                try:
                    rows.append((f"{path}, line {i + 1}", json.loads(line)))
                except ValueError as exc:
                    raise BatchError(f"{path}, line {i + 1}: not valid JSON ({exc})") from exc
        return rows
    raise BatchError(f"{path}: give a .yaml/.yml, .csv or .jsonl jobs file")


def read_jobs(path: str | Path) -> list[Job]:
    """The jobs of ``path``, each checked against its command's options (so a typo fails here,
    before Ray starts); names default to ``job_001``, ... and must be unique folder names."""
    from hew.mesh.io import input_file

    path = input_file(path, "jobs file (.yaml, .csv, .jsonl)")
    jobs: list[Job] = []
    for i, (where, row) in enumerate(_read_rows(path)):
        if not isinstance(row, dict):
            raise BatchError(f"{where}: a job must be a mapping such as {{kind: fit, target: "
                             f"scan.ply}}, not {type(row).__name__}")
        options = {str(k).replace("-", "_"): v for k, v in row.items()}
        kind = options.pop("kind", None)
        if kind not in KINDS:
            raise BatchError(f"{where}: kind is {kind!r}; give one of {', '.join(KINDS)}")
        name = str(options.pop("name", None) or f"job_{i + 1:03d}")
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", name) or name.endswith(".partial"):
            raise BatchError(f"{where}: name {name!r} is not a plain folder name (letters, "
                             "digits, '.', '_', '-'); it names the job's run folder in --out")
        if any(j.name == name for j in jobs):
            raise BatchError(f"{where}: name {name!r} is used by an earlier job; each job "
                             "needs its own run folder")
        given = [k for k in RESERVED if k in options]
        if given:
            raise BatchError(f"{where}: {', '.join(given)} is set by hew batch (each job runs in "
                             "--out/<name>; a rerun resumes), leave it out of the job")
        for key in PATH_OPTIONS:
            value = options.get(key)
            if isinstance(value, str) and Path(value).expanduser().exists():
                options[key] = str(Path(value).expanduser().resolve())
        job = Job(name, kind, options, where)
        job_argv(job, Path("/nonexistent/out"))  # parses: a bad option is refused now
        check_set_keys(job)
        jobs.append(job)
    if not jobs:
        raise BatchError(f"{path}: holds no jobs")
    return jobs


def check_set_keys(job: Job) -> None:
    """The keys of a generate / edit / texture job's ``set`` (``--set KEY=VALUE``), checked
    against GenerateConfig's settings now (dotted, or the flat names of earlier configs), so a
    misspelt key fails before Ray starts, with the list of valid keys; the values are checked
    by the job itself."""
    if job.kind not in ("generate", "edit", "texture") or job.options.get("set") is None:
        return
    from hew.generate.config import GenerateConfig, GenerateError

    items = job.options["set"]
    keys = {}
    for item in items if isinstance(items, list) else [items]:
        key, eq, _ = str(item).partition("=")
        if not eq:
            raise BatchError(f"{job.where}: set {item!r} must look like KEY=VALUE")
        keys[key.strip()] = None
    keys.pop("sds_config.seed", None)  # refused, with its reason, by the job's own config
    try:
        GenerateConfig.nested(keys)
    except GenerateError as exc:
        raise BatchError(f"{job.where}: set: {exc}") from None


def job_argv(job: Job, out: Path, *, resume: bool = False) -> list[str]:
    """The single command's argument list for ``job`` writing to ``out``, checked by its own
    parser (BatchError with the parser's message where an option is unknown or wrong)."""
    from hew.cli import build_parser

    options = dict(job.options)
    argv = [job.kind]
    positional = POSITIONAL.get(job.kind)
    if positional in options:
        argv.append(str(options.pop(positional)))
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        values = value if isinstance(value, list) else [value]  # e.g. set: [a=1, b=2]
        for v in values:
            if v is True:
                argv.append(flag)
            elif v is not False and v is not None:
                argv += [flag, str(v)]
    argv += ["--out", str(out), "--quiet"]
    if resume:
        argv.append("--resume")
    message = io.StringIO()
    try:
        with contextlib.redirect_stderr(message):
            build_parser().parse_args(argv)
    except SystemExit:
        last = message.getvalue().strip().splitlines()[-1:] or ["bad options"]
        raise BatchError(f"{job.where}: {last[0].split(': error: ', 1)[-1]} (as hew "
                         f"{job.kind} options)") from None
    return argv


def hew_batch_job(argv: list[str], log_path: str) -> dict:
    """In a Ray worker: run one single command in this process, its output into ``log_path``.
    Returns {"status": "finished" | "failed", "error", "device", "seconds"}; a user-facing
    failure (the errors ``hew.cli.main`` prints without a traceback) is a result, anything else
    raises (and the driver retries). Named so that Ray's title for the worker running it,
    ``ray::hew_batch_job``, tells hew.run.outputs that a live hew process writes the run."""
    import ray

    from hew.cli import build_parser

    gpus = ray.get_gpu_ids()
    device = f"{socket.gethostname()}:{'cuda:' + ','.join(map(str, gpus)) if gpus else 'cpu'}"
    start = time.perf_counter()
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as log, _job_output(log):
        print(f"$ hew {' '.join(argv)}", flush=True)
        args = build_parser().parse_args(argv)
        import hew.device  # noqa: F401  (Warp's log level, as hew.cli.main sets it)

        try:
            args.run(args)
        except (ValueError, FileNotFoundError, RuntimeError) as exc:
            print(f"hew {args.command}: error: {exc}", flush=True)
            return {"status": "failed", "error": str(exc), "device": device,
                    "seconds": time.perf_counter() - start}
    return {"status": "finished", "error": "", "device": device,
            "seconds": time.perf_counter() - start}


class _ThreadStreams(io.TextIOBase):
    """sys.stdout / sys.stderr of a worker running several jobs at once in threads: each
    thread's writes go to its own job's log (``contextlib.redirect_stdout`` swaps the stream
    for the whole process, so two jobs would write into one log)."""

    def __init__(self, fallback) -> None:
        import threading

        self.fallback, self.local = fallback, threading.local()

    def target(self):
        return getattr(self.local, "stream", None) or self.fallback

    def write(self, text: str) -> int:
        return self.target().write(text)

    def flush(self) -> None:
        self.target().flush()

    def isatty(self) -> bool:
        return False


@contextlib.contextmanager
def _job_output(log):
    """This job's stdout and stderr into ``log``: per thread where the worker installed
    _ThreadStreams, else for the process."""
    if isinstance(sys.stdout, _ThreadStreams) and isinstance(sys.stderr, _ThreadStreams):
        sys.stdout.local.stream = sys.stderr.local.stream = log
        try:
            yield
        finally:
            sys.stdout.local.stream = sys.stderr.local.stream = None
    else:
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            yield


class HewBatchWorker:
    """The Ray actor that runs jobs (:func:`hew_batch_job`): one per worker slot on the CPU,
    one per GPU (``slots`` jobs at once in threads, ``--jobs-per-gpu``). It keeps the guidance's
    loaded models (``hew.guidance.sds.KeptComponents``) for every generate / edit / texture job
    after the first, so they load once per worker, not once per job; each job still builds its
    own guidance (its seed and prompt) over them, so its output is the single command's.
    ``threads``: torch's intra-op threads (the worker's share of the CPUs, so that workers do
    not oversubscribe them). Ray titles the process ``ray::HewBatchWorker.hew_job`` while a
    job runs: "hew" in it tells hew.run.outputs that a live hew process writes the run."""

    def __init__(self, slots: int = 1, threads: int | None = None) -> None:
        from hew.guidance.sds import KeptComponents

        self.kept = KeptComponents()
        if threads:
            import torch

            torch.set_num_threads(threads)
        if slots > 1:
            sys.stdout, sys.stderr = _ThreadStreams(sys.stdout), _ThreadStreams(sys.stderr)
        warm_up_worker()

    def hew_job(self, argv: list[str], log_path: str) -> dict:
        from hew.guidance import sds, weights

        with sds.keep_components(self.kept):
            result = hew_batch_job(argv, log_path)
        # loads from disk in this worker so far (the summary shows them; the test counts them)
        result.update(guidance_loads=weights.LOADS, worker=f"{socket.gethostname()}:{os.getpid()}")
        return result


def warm_up_worker() -> None:
    """What every job of a worker would otherwise set up on its own first: hew's modules
    imported and Warp initialised (its kernel modules load from Warp's disk cache on first
    use)."""
    import hew.cli  # noqa: F401
    import hew.device  # noqa: F401  (Warp's log level, as hew.cli.main sets it)


def _main_metrics(run: Path) -> dict:
    """The summary's metric columns from a finished run's metrics.json (blank where a kind has
    none)."""
    from hew.evaluate.report import _face_check_text

    try:
        m = json.loads((run / "metrics.json").read_text())
    except (OSError, ValueError):
        return {}
    chamfer = m.get("chamfer") or {}
    return {
        "chamfer_relative": chamfer.get("relative"),
        "normal_consistency": m.get("normal_consistency"),
        "silhouette_iou": m.get("silhouette_iou"),
        "self_intersection_ratio": (m.get("self_intersection") or {}).get("ratio"),
        "landmark_error_relative": (m.get("landmark_error") or {}).get("mean_relative"),
        "landmark_drift_relative": (m.get("landmark_drift") or {}).get("mean_relative"),
        "face_check": (_face_check_text(m["face_check"]) if m.get("face_check") is not None
                       else ""),
    }


def _write_summary(out: Path, rows: list[dict]) -> None:
    # Written beside, then renamed: a reader never sees half a table.
    for name, write in (("summary.json", lambda fh: json.dump(rows, fh, indent=2)),
                        ("summary.csv", lambda fh: _write_csv(fh, rows))):
        tmp = out / f".{name}.tmp"
        with open(tmp, "w", newline="") as fh:
            write(fh)
        os.replace(tmp, out / name)


def _write_csv(fh, rows: list[dict]) -> None:
    writer = csv.DictWriter(fh, fieldnames=SUMMARY_FIELDS)
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row.get(k) is None else row[k] for k in SUMMARY_FIELDS})


def _ray_init(address: str | None, num_cpus: int | None, temp_dir: str | None) -> bool:
    """Connect to ``address``, or start a local cluster on 127.0.0.1 (no dashboard). True when
    this call started Ray (and so shuts it down)."""
    try:
        import ray
    except ImportError as exc:
        raise BatchError("hew batch needs Ray: pip install -e \".[batch]\"") from exc
    if ray.is_initialized():
        return False
    kwargs = dict(include_dashboard=False, log_to_driver=False, logging_level="WARNING",
                  configure_logging=True)
    if address:
        ray.init(address=address, **kwargs)
    else:
        ray.init(num_cpus=num_cpus or min(os.cpu_count() or 1, 8),
                 _node_ip_address="127.0.0.1", _temp_dir=temp_dir, **kwargs)
    return True


def run_batch(jobs_path: str | Path, out: str | Path, *, address: str | None = None,
              num_cpus: int | None = None, jobs_per_gpu: int = 1, retries: int = 1,
              force: bool = False, temp_dir: str | None = None,
              log: Callable[[str], None] = print, progress: bool = True) -> list[dict]:
    """Run every job of ``jobs_path`` into ``out/<name>`` on Ray and write ``out/summary.csv``
    and ``summary.json``; returns the summary rows (``status``: finished, skipped (finished
    before), failed). ``force`` reruns finished jobs; ``retries`` more attempts per failed job;
    ``jobs_per_gpu`` jobs share a GPU where the cluster has GPUs; ``progress``: a bar for the
    whole batch on stderr (the state lines go to ``log`` all the same)."""
    from hew.run.outputs import _run_status

    if retries < 0 or jobs_per_gpu < 1:
        raise BatchError("--retries must be >= 0 and --jobs-per-gpu >= 1")
    jobs = read_jobs(jobs_path)
    out = Path(out).expanduser().resolve()
    if out.exists() and not out.is_dir():
        raise BatchError(f"--out {out} is a file: give the folder the batch writes its runs "
                         "into")
    out.mkdir(parents=True, exist_ok=True)
    rows = {j.name: {"job": j.name, "kind": j.kind, "status": "pending", "attempts": 0,
                     "out": str(out / j.name)} for j in jobs}
    todo = []
    for job in jobs:
        if not force and _run_status(out / job.name) == "finished":
            rows[job.name].update(status="skipped", **_main_metrics(out / job.name))
            log(f"{job.name}: skipped (finished earlier in {out / job.name})")
        else:
            todo.append(job)
    started = False
    try:
        if todo:
            t0 = time.perf_counter()
            started = _ray_init(address, num_cpus, temp_dir)
            _run_on_workers(todo, out, rows, started=started, ray_seconds=time.perf_counter() - t0,
                            jobs_per_gpu=jobs_per_gpu, retries=retries, force=force, log=log,
                            progress=progress)
    finally:
        if started:
            import ray

            ray.shutdown()
        summary = [rows[j.name] for j in jobs]
        _write_summary(out, summary)
    return summary


def _start_workers(ray, jobs: int, jobs_per_gpu: int) -> tuple[Callable[[], object], list]:
    """The batch's HewBatchWorker actors: ``(start_one, slots)``, one entry in ``slots`` per
    job slot (an actor with several slots appears that many times): one actor per GPU with
    ``jobs_per_gpu`` slots where the cluster has GPUs, else one per CPU with one slot; never
    more than the jobs need. ``start_one()`` starts another (a killed one's replacement: Ray's
    own restart would fail the jobs sent to it meanwhile as "the actor is restarting")."""
    resources = ray.cluster_resources()
    gpus, cpus = int(resources.get("GPU", 0)), int(resources.get("CPU", 0))
    if gpus:
        count, slots = min(gpus, -(-jobs // jobs_per_gpu)), jobs_per_gpu
        options = {"num_gpus": 1, "num_cpus": 1}
    else:
        count, slots = max(1, min(cpus, jobs)), 1
        options = {"num_cpus": 1}
    actor = ray.remote(HewBatchWorker).options(max_restarts=0, max_task_retries=0,
                                               max_concurrency=slots, **options)

    def start_one():
        # Ray gives a one-CPU worker OMP_NUM_THREADS=1; torch is told the same explicitly, so
        # a worker never runs more threads than its share of the machine's cores
        return actor.remote(slots, threads=1 if not gpus else None)

    workers = [start_one() for _ in range(count)]
    return start_one, [w for w in workers for _ in range(slots)]


def _run_on_workers(todo: list[Job], out: Path, rows: dict, *, started: bool,
                    ray_seconds: float, jobs_per_gpu: int, retries: int, force: bool,
                    log: Callable[[str], None], progress: bool) -> None:
    """Run ``todo`` on the batch's workers (Ray is up), updating ``rows``: each job on a free
    worker slot, a crashed one again (``retries`` times) and then reported."""
    from collections import deque

    from tqdm import tqdm

    from hew.run.outputs import _checkpoints, _run_status, partial_dir

    bar = tqdm(total=len(todo), desc="hew batch", unit="job", file=sys.stderr,
               disable=not progress, dynamic_ncols=True)

    def say(line: str) -> None:  # a state line, with the bar cleared and drawn again
        with tqdm.external_write_mode(nolock=True):
            log(line)

    try:
        import ray

        resources = ray.cluster_resources()
        say(f"ray: {'started' if started else 'joined'} a cluster with "
            f"{resources.get('CPU', 0):g} CPUs, {resources.get('GPU', 0):g} GPUs in "
            f"{ray_seconds:.1f} s; {len(todo)} of {len(rows)} jobs to run")
        start_one, free = _start_workers(ray, len(todo), jobs_per_gpu)
        queue, pending, replaced = deque(todo), {}, {}

        def replacement(worker):
            """The worker that takes a dead actor's slots (one per dead actor)."""
            key = worker._actor_id.hex()
            if key not in replaced:
                ray.kill(worker, no_restart=True)
                replaced[key] = start_one()
            return replaced[key]

        def submit(job: Job, worker) -> None:
            run = out / job.name
            resume = (job.kind != "fit" and not force
                      and _run_status(partial_dir(run)) is not None
                      and bool(_checkpoints(partial_dir(run))))
            rows[job.name]["attempts"] += 1
            argv = job_argv(job, run, resume=resume)
            if force:
                argv.append("--force")
            ref = worker.hew_job.remote(argv, str(out / "logs" / f"{job.name}.log"))
            pending[ref] = (job, time.perf_counter(), worker)
            say(f"{job.name}: {'resumed' if resume else 'started'} "
                f"(attempt {rows[job.name]['attempts']})")

        done = 0
        while queue or pending:
            while queue and free:
                submit(queue.popleft(), free.pop(0))
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            job, t_start, worker = pending.pop(ref)
            row = rows[job.name]
            try:
                result = ray.get(ref)
                retry = False
            except Exception as exc:  # a worker crash or an unexpected error: worth a retry
                if isinstance(exc, ray.exceptions.RayActorError):  # the worker died
                    worker = replacement(worker)
                result = {"status": "failed", "error": str(exc).strip().splitlines()[-1],
                          "device": "", "seconds": time.perf_counter() - t_start}
                retry = row["attempts"] <= retries
            free.append(worker)
            row.update(status=result["status"], error=result["error"],
                       device=result["device"], wall_seconds=round(result["seconds"], 3),
                       worker=result.get("worker", ""),
                       guidance_loads=result.get("guidance_loads"))
            if retry:
                say(f"{job.name}: crashed ({row['error']}); retrying")
                queue.appendleft(job)
                continue
            done += 1
            bar.update(1)
            if result["status"] == "finished":
                row.update(_main_metrics(out / job.name))
                say(f"[{done}/{len(todo)}] {job.name}: finished in "
                    f"{result['seconds']:.1f} s on {result['device']}")
            else:
                say(f"[{done}/{len(todo)}] {job.name}: failed: {result['error']} "
                    f"(log: {out / 'logs' / (job.name + '.log')})")
    finally:
        bar.close()


def main_batch(args) -> int:
    """``hew batch``'s handler: 1 when any job failed (after all ran), else 0."""
    summary = run_batch(args.jobs, args.out, address=args.address, num_cpus=args.num_cpus,
                        jobs_per_gpu=args.jobs_per_gpu, retries=args.retries, force=args.force,
                        temp_dir=args.ray_temp_dir, progress=not args.quiet)
    failed = [r["job"] for r in summary if r["status"] == "failed"]
    counts = {s: sum(r["status"] == s for r in summary) for s in ("finished", "skipped",
                                                                   "failed")}
    print(f"{counts['finished']} finished, {counts['skipped']} skipped (finished earlier), "
          f"{counts['failed']} failed; summary in {Path(args.out) / 'summary.csv'}")
    if failed:
        print(f"hew batch: error: {len(failed)} job(s) failed: {', '.join(failed)}",
              file=sys.stderr)
        return 1
    return 0
