"""Stage 2: Warp FEM soft-tissue refinement with material fitting.

tets (pytetwild, embedding) -> boundary (rig-driven Dirichlet set, clusters, skinned targets)
-> fem (Warp fixed-corotated kernels) -> solver (backward Euler by Newton + PCG) -> adjoint
(differentiable rollout) -> stage2.refine (Adam on per-cluster log E); metrics for benchmarks.
Importing this package does not import Warp; the submodules that need it do.
"""
