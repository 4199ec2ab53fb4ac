"""``hew bench``: the quick CPU run and its JSON contract, that it times the product's steps,
and the cross-check that hew generate's geometry step (on CUDA captured) and the
TextDeformer-style reference (eager torch, igl.grad, cholespy) compute the same vertices, loss
and d loss / d W. Not a timing test."""

import json
import time

import numpy as np
import pytest
import trimesh

from hew import bench
from hew.cli import main


def _bench_cli(capsys, *args):
    code = main(["bench", *map(str, args)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_quick_cpu_json_has_the_documented_keys(capsys):
    code, out, err = _bench_cli(capsys, "--device", "cpu", "--quick", "--json",
                                "--resolution", 48, "--repeats", 1, "--warmup", 0)
    assert code == 0, err
    report = json.loads(out)
    # The documented keys (hew.cli.BENCH_JSON_DOC) are a contract: nothing more, nothing less.
    assert set(report) == {"schema", "device", "mesh", "config", "hew", "fit_step",
                           "reference", "comparison", "goals"}
    assert set(report["fit_step"]) == {"ms", "captured", "views", "resolution", "solver"}
    assert report["schema"] == "hew.bench/2"
    assert set(report["device"]) == {"name", "alias", "warp", "torch"}
    assert report["mesh"] == {"template": "makehuman", "vertices": 4200, "faces": 8356,
                              "components": 1}
    assert report["config"]["resolution"] == 48 and report["config"]["views"] == 4
    h, r, c = report["hew"], report["reference"], report["comparison"]
    assert set(h) == {"iteration", "solver", "captured", "setup_ms", "step_ms", "host_ms",
                      "throughput_ms", "busy_ms", "poisson_rel_residual", "loss"}
    assert set(r) == {"rasterizer", "rasterizer_note", "solver", "setup_ms", "factor_ms",
                      "iteration_ms", "loss"}
    assert set(c) == {"speedup", "vertices_max_abs_diff", "vertices_max_rel_diff",
                      "grad_w_rel_diff", "loss_rel_diff", "same_rasterizer"}
    assert set(report["goals"]) == {"host_ms_max", "host_ms_met"}
    assert h["step_ms"] > 0 and h["host_ms"] > 0 and h["throughput_ms"] > 0
    assert r["iteration_ms"] > 0
    for side in (h, r):
        assert set(side["loss"]) == {"sds", "landmark", "contour", "total"}
    # No CUDA here: eager, no busy time, no host-time verdict, and the reference says plainly
    # that it did not use nvdiffrast.
    assert h["captured"] is False and h["busy_ms"] is None
    assert report["goals"]["host_ms_met"] is None
    assert r["rasterizer"] == "hew.render torch ops" and "nvdiffrast" in r["rasterizer_note"]
    assert c["same_rasterizer"] is True
    # The cross-check on the built-in head (Cholesky on both sides on the CPU).
    assert c["vertices_max_rel_diff"] < 1e-5
    assert c["grad_w_rel_diff"] < 1e-2
    assert c["loss_rel_diff"] < 1e-3
    assert h["poisson_rel_residual"] < 1e-4
    table = bench.format_table(report)
    for line in ("step, synchronised", "host time to issue one step", "nvdiffrast needs CUDA",
                 "speedup", "fit step (hew fit: GeometryIteration)"):
        assert line in table


def _mirrored_spheres(rng):
    """Two icospheres mirrored across x = 0 (two components, an exact mirror map), with
    landmarks on random faces: a small template for the CG cross-check."""
    from hew.templates import HeadTemplate, Landmarks

    s = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    a = np.asarray(s.vertices) * [1.0, 1.2, 0.9] + [0.7, 0.05, 0.0]
    fa = np.asarray(s.faces)
    b = a * [-1.0, 1.0, 1.0]
    fb = fa[:, [0, 2, 1]] + len(a)  # reflection flips the winding: flip it back
    v = np.vstack([a, b])
    f = np.vstack([fa, fb]).astype(np.int32)
    n = len(a)
    mirror = np.concatenate([np.arange(n) + n, np.arange(n)])
    lf = rng.choice(len(f), 24, replace=False)
    bary = rng.dirichlet(np.ones(3), size=24)
    return HeadTemplate(name="spheres", vertices=v, faces=f, mirror=mirror,
                        landmarks=Landmarks(np.arange(24), lf, bary))


def test_generate_step_matches_reference(device, rng):
    """The product's geometry step (hew generate's GeometryIteration; on CUDA the captured
    CG path, on the CPU the Cholesky solver) against the reference, term by term, on a mesh of
    two components."""
    template = _mirrored_spheres(rng)
    cfg = bench.BenchConfig.quick(resolution=40, repeats=1, warmup=0, w_noise=0.1,
                                  seed=int(rng.integers(1 << 30)), nvdiffrast=False)
    report = bench.run_bench(cfg, device, template=template)
    h, c = report["hew"], report["comparison"]
    assert report["mesh"]["components"] == 2
    assert h["captured"] == device.startswith("cuda")
    assert h["poisson_rel_residual"] < 1e-4
    for term, value in report["reference"]["loss"].items():
        assert h["loss"][term] == pytest.approx(value, rel=2e-3, abs=1e-9), term
    # W's noise moves the landmarks and the silhouette: neither term is zero
    assert report["reference"]["loss"]["landmark"] > 1e-7
    assert report["reference"]["loss"]["contour"] > 1e-5
    assert c["vertices_max_rel_diff"] < 1e-5
    assert c["grad_w_rel_diff"] < 1e-2
    assert c["loss_rel_diff"] < 1e-3


def test_bench_times_the_step_hew_generate_runs(device, rng, monkeypatch):
    """hew bench's headline is the GeometryIteration that hew.generate's AvatarPipeline builds
    (``_geometry_iteration``, the code hew generate runs), stepped through its own ``step``:
    the first step for the cross-check, then warm-up, synchronised, issued-only and
    back-to-back steps."""
    from hew.generate.loop import AvatarPipeline
    from hew.iteration import GeometryIteration

    built, calls = [], []
    build = AvatarPipeline._geometry_iteration
    monkeypatch.setattr(AvatarPipeline, "_geometry_iteration",
                        lambda self: built.append(build(self)) or built[-1])
    step = GeometryIteration.step
    monkeypatch.setattr(GeometryIteration, "step", lambda self: calls.append(self) or step(self))
    cfg = bench.BenchConfig.quick(resolution=32, repeats=2, warmup=1, reference=False,
                                  seed=int(rng.integers(1 << 30)))
    report = bench.run_bench(cfg, device, template=_mirrored_spheres(rng))
    assert len(built) == 1
    headline = [it for it in calls if it is built[0]]
    assert len(headline) == 1 + 1 + 2 + 2 + 20 + (2 if device.startswith("cuda") else 0)
    assert report["hew"]["captured"] == built[0].captured == device.startswith("cuda")


def test_bench_times_the_fit_step_users_run(device, rng, monkeypatch):
    """hew bench's fit_step is GeometryIteration.step on hew.fit's iteration (the code hew fit
    runs), captured as CUDA graphs on CUDA."""
    from hew.iteration import GeometryIteration

    calls = []
    step = GeometryIteration.step
    monkeypatch.setattr(GeometryIteration, "step", lambda self: calls.append(self) or step(self))
    cfg = bench.BenchConfig.quick(resolution=32, repeats=2, warmup=0, reference=False,
                                  seed=int(rng.integers(1 << 30)))
    report = bench.run_bench(cfg, device, template=_mirrored_spheres(rng))
    f = report["fit_step"]
    fit_steps = [it for it in calls if it is calls[-1]]  # the fit step is timed last
    assert len(fit_steps) == 3 and len({id(it) for it in calls}) == 2  # 1 warm-up + 2 timed
    assert f["ms"] > 0 and f["views"] == cfg.views and f["resolution"] == 32
    assert f["captured"] == device.startswith("cuda")
    assert "fit step (hew fit: GeometryIteration)" in bench.format_table(report)


def test_bad_settings_are_reported(capsys):
    with pytest.raises(bench.BenchError, match="resolution must be positive"):
        bench.run_bench(bench.BenchConfig(resolution=0), "cpu")
    code, _, err = _bench_cli(capsys, "--device", "cpu", "--repeats", 0)
    assert code == 1 and "repeats must be positive" in err


def test_median_ms_is_the_one_timer(rng):
    """hew.bench.timing.median_ms (hew bench and bench/*.py): warm-up calls run first and are
    not timed, every timed call sits between two syncs, the median is taken."""
    from hew.bench.timing import device_sync, median_ms

    events, sleeps = [], list(rng.uniform(0.001, 0.004, 5))
    warm, repeats = 2, len(sleeps)
    schedule = [0.03] * warm + sleeps  # the warm-up calls are slow: they must not count

    def fn():
        events.append("fn")
        time.sleep(schedule[len([e for e in events if e == "fn"]) - 1])

    ms = median_ms(fn, lambda: events.append("sync"), repeats, warmup=warm)
    assert events[:warm] == ["fn"] * warm
    assert events[warm:] == ["sync", "fn", "sync"] * repeats
    assert 1e3 * np.median(sleeps) <= ms < 1e3 * np.median(sleeps) + 10.0
    device_sync("cpu")()  # the CPU has nothing to wait for
