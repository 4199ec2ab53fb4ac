"""Rasterizer benchmark: project + rasterize + interpolate (vertex normals) + antialias, forward
and backward, on procedural sphere meshes.

    python bench/raster.py [--device cpu|cuda] [--quick] [--json out.json] [--nvdiffrast]
                           [--resolutions 512 1024] [--views 1 4] [--triangles 6400 10000 100000]

Times are medians over ``--repeats`` iterations in milliseconds, each iteration synchronised:

- ``fwd``: the Warp-array chain (``hew.render.Renderer``) forward only;
- ``fwd+bwd``: forward recorded on a ``wp.Tape`` plus ``tape.backward`` seeded with ones
  (the gradient of the image sum), gradients reaching the world vertices;
- ``graph``: the same iteration captured once in a CUDA graph (``wp.ScopedCapture``) and
  replayed with ``wp.capture_launch`` (CUDA only);
- ``torch``: the torch API (``rasterize``/``interpolate``/``antialias`` autograd functions and
  ``Cameras.clip_positions``) forward and ``loss.backward()``, when torch can use the device;
- ``bridge``: the same through ``hew.render.TorchRenderer`` (torch tensors in and out of one
  taped Warp chain, replayed from two CUDA graphs on CUDA);
- ``nvdr`` (``--nvdiffrast``, CUDA): the same chain through nvdiffrast when it is importable
  (built from its public source for the measurement; nothing of it is part of hew), and
  ``same_tri``, the fraction of pixels where both rasterizers pick the same triangle;
- ``busy`` / ``nvdr_busy``: GPU busy time of one graph replay / one nvdiffrast iteration (the
  union of its kernels', copies' and memsets' intervals, torch.profiler): the work on the GPU
  alone, which does not depend on the host's speed (nvdiffrast is launched from Python, so on a
  slow host its wall time is the host's).

The first iteration (kernel compile, buffer allocation) is not timed. On CPU the default sizes
are small (``--quick`` sizes) so the run takes a minute or two; pass sizes to override.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hew.bench.timing import (  # noqa: E402
    device_busy_ms,
    device_sync,
    kernel_times_us,
    median_ms,
)
from hew.device import resolve_device  # noqa: E402
from hew.render.cameras import orbit_cameras  # noqa: E402
from hew.render.renderer import Renderer  # noqa: E402

QUICK = {"resolutions": [128, 256], "views": [1, 4], "triangles": [6400, 10000, 100000]}
FULL = {"resolutions": [512, 1024], "views": [1, 4], "triangles": [6400, 10000, 100000]}


def sphere(num_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A welded UV sphere with about ``num_faces`` triangles (seams merged so antialias sees
    only true silhouettes)."""
    n = max(4, int(round(np.sqrt(num_faces / 4))))  # count=[n, n] gives about 4 n^2 faces
    m = trimesh.creation.uv_sphere(radius=1.0, count=[n, n])
    m.merge_vertices()
    m.remove_unreferenced_vertices()
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32)


def _median_ms(fn, repeats: int, device) -> float:
    return median_ms(fn, device_sync(device), repeats)


def bench_case(
    device,
    res: int,
    views: int,
    faces_target: int,
    repeats: int,
    graph: bool,
    use_torch: bool,
    nvdiffrast: bool = False,
    splits: int | None = None,
    walk: int = 8,
    profile: bool = False,
) -> dict:
    verts, faces = sphere(faces_target)
    cams = orbit_cameras(np.linspace(0, 360, views, endpoint=False), 10.0, 3.0, 45.0)
    rend = Renderer(
        faces,
        len(verts),
        res,
        res,
        batch=views,
        device=device,
        raster_splits=splits,
        antialias_walk=walk,
    )
    v_w = wp.array(verts, dtype=wp.vec3, device=device, requires_grad=True)
    normals = wp.array(
        trimesh.Trimesh(verts, faces, process=False).vertex_normals.astype(np.float32),
        dtype=float,
        device=device,
        requires_grad=True,
    )
    mvp = wp.array(cams.view_projection.numpy(), dtype=wp.mat44, device=device)
    seed = wp.ones((views, res, res, 3), dtype=float, device=device)
    tape = wp.Tape()

    def forward():
        pos = rend.project(v_w, mvp)
        rast = rend.rasterize(pos, validate=False)
        return rend.antialias(rend.interpolate(normals, rast), rast, pos)

    def forward_backward():
        tape.reset()
        with tape:
            out = forward()
        tape.zero()
        tape.backward(grads={out: seed})

    forward_backward()  # compile and allocate
    wp.synchronize_device(device)
    row = {
        "device": str(device),
        "resolution": res,
        "views": views,
        "triangles": len(faces),
        "vertices": len(verts),
        "fwd_ms": _median_ms(forward, repeats, device),
        "fwd_bwd_ms": _median_ms(forward_backward, repeats, device),
        "coverage": float(
            (rend.rasterize(rend.project(v_w, mvp), validate=False).numpy()[..., 3] > 0).mean()
        ),
    }
    if profile and device.is_cuda:
        row["kernels_us"] = kernel_times_us(forward_backward, repeats)
    if graph and device.is_cuda:
        with wp.ScopedCapture(device=device) as capture:
            forward_backward()
        row["graph_ms"] = _median_ms(lambda: wp.capture_launch(capture.graph), repeats, device)
        row["graph_busy_ms"] = device_busy_ms(lambda: wp.capture_launch(capture.graph), repeats)
        # Throughput of back-to-back replays (launch latency hidden).
        n = max(repeats, 20)
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        for _ in range(n):
            wp.capture_launch(capture.graph)
        wp.synchronize_device(device)
        row["graph_throughput_ms"] = (time.perf_counter() - t0) * 1e3 / n
    if use_torch:
        row.update(bench_torch(device, verts, faces, cams, res, repeats, nvdiffrast, walk))
    return row


def bench_torch(device, verts, faces, cams, res, repeats, nvdiffrast=False, walk=8) -> dict:
    import torch

    from hew import render as R
    from hew.device import torch_device

    if device.is_cuda and not torch.cuda.is_available():
        return {"torch_ms": None, "bridge_ms": None}
    tdev = torch_device(device)
    v = torch.as_tensor(verts, device=tdev).requires_grad_(True)
    tri = torch.as_tensor(faces, device=tdev)
    wings = R.edge_wings(tri)
    cams = cams.to(tdev)
    normals = R.vertex_normals(v.detach(), tri)

    def step():
        pos = cams.clip_positions(v)
        rast = R.rasterize(pos, tri, (res, res), validate=False)
        img = R.interpolate(normals, rast, tri, validate=False)
        out = R.antialias(img, rast, pos, tri, wings, validate=False, max_walk=walk)
        out.sum().backward()

    bridge = R.TorchRenderer(
        faces,
        len(verts),
        res,
        res,
        len(cams),
        3,
        device=device,
        validate=False,
        antialias_walk=walk,
    )
    mvp = cams.view_projection.contiguous()

    def bridge_step():
        img, _ = bridge(v, mvp, normals)
        img.sum().backward()

    def timed(fn):  # one warm-up call (and, for the bridge on CUDA, graph capture)
        return median_ms(fn, device_sync(tdev), repeats, warmup=1)

    result = {"torch_ms": timed(step), "bridge_ms": timed(bridge_step)}
    if nvdiffrast and tdev.type == "cuda":
        result.update(bench_nvdiffrast(v, tri, cams, normals, res, timed))
    return result


def bench_nvdiffrast(v, tri, cams, normals, res, timed) -> dict:
    """The same chain through nvdiffrast, if it is importable (build it from its public source
    for the measurement; hew neither ships nor builds it). Also the fraction of pixels where
    both rasterizers see the same triangle (nvdiffrast's rows flipped to hew's convention)."""
    try:
        import nvdiffrast.torch as dr
    except ImportError as exc:
        return {"nvdiffrast_ms": None, "nvdiffrast_note": f"not importable: {exc}"}
    import torch

    from hew import render as R

    glctx = dr.RasterizeCudaContext(device=v.device)
    topo = dr.antialias_construct_topology_hash(tri)

    def step():
        pos = cams.clip_positions(v)
        rast, _ = dr.rasterize(glctx, pos, tri, (res, res))
        out, _ = dr.interpolate(normals, rast, tri)
        dr.antialias(out, rast, pos, tri, topology_hash=topo).sum().backward()

    ms = timed(step)
    busy = device_busy_ms(step, 10)
    with torch.no_grad():
        pos = cams.clip_positions(v)
        ids_dr = torch.flip(dr.rasterize(glctx, pos, tri, (res, res))[0][..., 3], dims=[1])
        ids_hew = R.rasterize(pos, tri, (res, res), validate=False)[..., 3]
        agree = (ids_dr == ids_hew).float().mean().item()
    return {"nvdiffrast_ms": ms, "nvdiffrast_busy_ms": busy, "nvdiffrast_same_triangle": agree}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    parser.add_argument("--resolutions", type=int, nargs="+")
    parser.add_argument("--views", type=int, nargs="+")
    parser.add_argument("--triangles", type=int, nargs="+")
    parser.add_argument("--repeats", type=int, default=None, help="default 50 on CUDA, 3 on CPU")
    parser.add_argument("--quick", action="store_true", help="small images (the CPU default)")
    parser.add_argument("--no-graph", action="store_true", help="skip CUDA-graph capture")
    parser.add_argument("--no-torch", action="store_true", help="skip the torch-API timing")
    parser.add_argument(
        "--nvdiffrast",
        action="store_true",
        help="also time nvdiffrast (CUDA) when it is importable",
    )
    parser.add_argument(
        "--splits",
        type=int,
        default=None,
        help="threads per triangle in the visibility pass (Renderer.raster_splits; default: "
        "hew.render.ops.default_raster_splits, 4 on CUDA, 1 on the CPU)",
    )
    parser.add_argument(
        "--aa-walk",
        type=int,
        default=8,
        help="antialias walk length (Renderer.antialias_walk; 0 = nvdiffrast's rule)",
    )
    parser.add_argument(
        "--profile", action="store_true", help="also time every kernel of fwd+bwd (CUDA)"
    )
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()

    device = resolve_device(args.device)
    sizes = QUICK if (args.quick or device.is_cpu) else FULL
    resolutions = args.resolutions or sizes["resolutions"]
    views = args.views or sizes["views"]
    triangles = args.triangles or sizes["triangles"]
    repeats = args.repeats or (3 if device.is_cpu else 50)

    rows = []
    header = (
        f"{'res':>5} {'B':>2} {'tris':>7} {'cover':>5} {'fwd':>8} {'fwd+bwd':>8} "
        f"{'graph':>8} {'graph/it':>8} {'torch':>8} {'bridge':>8}"
        + (f" {'nvdr':>8} {'same_tri':>8} {'busy':>8} {'nvdr_bsy':>8}" if args.nvdiffrast else "")
        + f"   (ms, {device.alias}: {device.name})"
    )
    print(header)
    for res in resolutions:
        for b in views:
            for t in triangles:
                row = bench_case(
                    device,
                    res,
                    b,
                    t,
                    repeats,
                    not args.no_graph,
                    not args.no_torch,
                    args.nvdiffrast,
                    args.splits,
                    args.aa_walk,
                    args.profile,
                )
                rows.append(row)

                def fmt(key, row=row):
                    val = row.get(key)
                    return f"{val:8.3f}" if isinstance(val, float) else f"{'-':>8}"

                print(
                    f"{res:5d} {b:2d} {row['triangles']:7d} {row['coverage']:5.2f} {fmt('fwd_ms')} "
                    f"{fmt('fwd_bwd_ms')} {fmt('graph_ms')} {fmt('graph_throughput_ms')} "
                    f"{fmt('torch_ms')} {fmt('bridge_ms')}"
                    + (
                        f" {fmt('nvdiffrast_ms')} {fmt('nvdiffrast_same_triangle')}"
                        f" {fmt('graph_busy_ms')} {fmt('nvdiffrast_busy_ms')}"
                        if args.nvdiffrast
                        else ""
                    ),
                    flush=True,
                )
                for name, us in sorted(row.get("kernels_us", {}).items(), key=lambda kv: -kv[1]):
                    print(f"        {us:9.1f} us  {name}")
    if args.json:
        from hew.render.ops import default_raster_splits

        meta = {
            "device": device.alias,
            "device_name": device.name,
            "warp": wp.__version__,
            "repeats": repeats,
            "raster_splits": args.splits or default_raster_splits(device),
            "antialias_walk": args.aa_walk,
        }
        args.json.write_text(json.dumps({"meta": meta, "results": rows}, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
