"""Debug gradients of hew's deformation on a Warp tape.

Records J -> H = W J -> ∇ᵀ A H -> Poisson solve (with its custom adjoint) -> vertices -> a small
loss on one ``wp.Tape``, then

1. checks every recorded kernel's adjoint against finite differences with
   ``warp.autograd.gradcheck_tape`` (the CG solve is a recorded function, not a kernel: its
   adjoint is checked end to end in step 2),
2. checks dLoss/dW of the whole chain against central finite differences,
3. writes the tape as GraphViz (``tape.dot``; render with ``dot -Tsvg tape.dot -o tape.svg``).

    python examples/tape_gradient_debugging.py [--device cpu|cuda] [--out DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import trimesh
import warp as wp
import warp.autograd

from hew.geometry.deform import deform
from hew.geometry.model import DeformModel
from hew.geometry.solvers import SolverCG


@wp.kernel
def weighted_square_loss(x: wp.array(dtype=wp.vec3d), target: wp.array(dtype=wp.vec3d),
                         loss: wp.array(dtype=wp.float64)):
    """loss += 0.5 |x_i - target_i|² (i-th vertex weighted by i/V, so that the loss sees
    more than the component mean, which the centroid constraint fixes)."""
    i = wp.tid()
    d = x[i] - target[i]
    wi = wp.float64(i) / wp.float64(x.shape[0])
    wp.atomic_add(loss, 0, wp.float64(0.5) * wi * wp.dot(d, d))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", type=Path, default=Path("."))
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)

    mesh = trimesh.creation.icosphere(1)
    V = mesh.vertices * [1.0, 1.2, 0.9]
    model = DeformModel(V, mesh.faces, device=args.device, dtype="float64")
    solver = SolverCG(model, preconditioner="jacobi", tol=1e-13)
    dev = model.device
    nf = model.num_faces

    # The state: J starts at the template's, W random, centroids the template's; every
    # buffer of the chain (H, the divergence, the solve, X) is preallocated in it.
    state = model.state("jw", w=rng.uniform(0.8, 1.2, (nf, 3)))
    w = state.w
    target = model.to_vec3(V * 1.1 + 0.05 * rng.standard_normal(V.shape))
    loss = wp.zeros(1, dtype=wp.float64, device=dev, requires_grad=True)

    tape = wp.Tape()
    with tape:
        x = deform(model, solver, state)
        wp.launch(weighted_square_loss, dim=model.num_vertices, inputs=[x, target],
                  outputs=[loss], device=dev)
    tape.backward(loss=loss)
    grad_w = w.grad.numpy().copy()
    print(f"loss = {loss.numpy()[0]:.6e}, |dL/dW| = {np.linalg.norm(grad_w):.3e}")

    # 1. Per-kernel adjoints against finite differences (the CG solve is a recorded function
    #    and is skipped here: gradcheck_tape checks kernel launches).
    ok = warp.autograd.gradcheck_tape(tape, eps=1e-6, atol=1e-6, rtol=1e-5,
                                      show_summary=True, raise_exception=False)
    print(f"gradcheck_tape (every recorded kernel): {'passed' if ok else 'FAILED'}")

    # 2. The whole chain, solve included: dL/dW against central differences.
    def loss_at(w_np: np.ndarray) -> float:
        # a second state (the tape's buffers stay as recorded), not taped
        xx = deform(model, solver, model.state("jw", w=w_np))
        out = wp.zeros(1, dtype=wp.float64, device=dev)
        wp.launch(weighted_square_loss, dim=model.num_vertices, inputs=[xx, target],
                  outputs=[out], device=dev)
        return float(out.numpy()[0])

    w0 = w.numpy()
    worst = 0.0
    for f, d in zip(rng.choice(nf, 8, replace=False), rng.integers(0, 3, 8), strict=True):
        e = np.zeros_like(w0)
        e[f, d] = 1e-6
        fd = (loss_at(w0 + e) - loss_at(w0 - e)) / 2e-6
        err = abs(fd - grad_w[f, d]) / max(abs(fd), 1e-12)
        worst = max(worst, err)
        print(f"  face {f:3d} axis {d}: tape {grad_w[f, d]: .6e}  fd {fd: .6e}  rel.err {err:.1e}")
    print(f"whole chain vs finite differences: worst relative error {worst:.1e}")

    dot = args.out / "tape.dot"
    tape.visualize(str(dot))
    print(f"wrote {dot} (render: dot -Tsvg {dot} -o tape.svg)")
    return 0 if ok and worst < 1e-4 else 1


if __name__ == "__main__":
    raise SystemExit(main())
