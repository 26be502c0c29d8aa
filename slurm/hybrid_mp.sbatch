#!/bin/bash
# Run a hybrid_mp scene across nodes with srun.
#   sbatch --nodes=2 --ntasks-per-node=32 slurm/hybrid_mp.sbatch SCENE [hybrid-mp options]
# Environment: HYBRID_MP_PYTHON (default: .venv/bin/python of the submit directory, else python3)
# names the interpreter that imports hybrid_mp, petsc4py, mpi4py and parallel h5py; load your
# site's modules above it. SRUN_MPI (default pmix) selects srun's MPI plugin.
#SBATCH --job-name=hybrid_mp
#SBATCH --time=02:00:00
#SBATCH --output=hybrid_mp-%j.out
set -euo pipefail

if [ $# -lt 1 ]; then
  echo "usage: sbatch [slurm options] slurm/hybrid_mp.sbatch SCENE [hybrid-mp options]" >&2
  exit 2
fi
cd "${SLURM_SUBMIT_DIR:-.}"
PY=${HYBRID_MP_PYTHON:-}
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1
ntasks=${SLURM_NTASKS:?not inside a Slurm allocation: submit with sbatch}

# A PMI mismatch between srun and the MPI library starts N single-rank copies that all write the
# same files. Check the world size on every rank before the real run.
srun --mpi="${SRUN_MPI:-pmix}" "$PY" -c "
import sys
from mpi4py import MPI
n = MPI.COMM_WORLD.size
if n != $ntasks:
    if MPI.COMM_WORLD.rank == 0 or n == 1:
        print(f'hybrid-mp: error: MPI world size {n} != SLURM_NTASKS $ntasks: srun and the MPI '
              'library disagree on PMI; set SRUN_MPI (srun --mpi=list shows the choices)',
              file=sys.stderr)
    sys.exit(2)
"

srun --mpi="${SRUN_MPI:-pmix}" "$PY" -m hybrid_mp "$@" --quiet
