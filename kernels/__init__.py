"""Warp kernels of hew: plain functions in plain modules, no torch and nothing of ``hew``.

Every kernel runs on CPU and CUDA and is differentiable on a ``wp.Tape`` unless its docstring
says otherwise (the CG kernels: the solve has an explicit adjoint, see ``hew.deform``).
"""
