"""hybrid_mp: water with air bubbles at every scale, on PETSc and MPI.

The package is a pipeline of stage components (advection, level set, later pressure,
particle level set, SPH bubbles, conversion) around a domain-decomposed PETSc DMDA grid.
See docs/architecture.md.
"""

__version__ = "0.1.0"
