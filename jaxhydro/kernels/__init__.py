"""The fast kernels: the plant of docs/model.md 1-3 on scalars, beside the reference
implementation (`jaxhydro.arm`, `jaxhydro.plant`) the tests hold them to.

* `scalar`: constant-folding arithmetic on scalars (Python floats or () arrays);
* `arm`: `ArmSpec` (the static geometry) and the folded Newton-Euler recursion;
* `symbolic`: closed forms of T, h and M generated with sympy, per geometry;
* `plant`: `PlantKernel`, the right-hand side of (16) used by the fast rollout.
"""
