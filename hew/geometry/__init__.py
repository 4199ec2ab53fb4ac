"""The deformation: the template's static operators (``model``), the Poisson solvers
(``solvers``), Jacobians to vertices (``deform``) and blendshape transfer (``transfer``).
"""
