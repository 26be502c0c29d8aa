"""hybrid_mp.stack: the Open MPI choices a singleton (a 1-rank run without a launcher) starts with."""

import os
import subprocess
import sys

from hybrid_mp import stack


def test_singleton_choices_only_without_a_launcher_and_never_over_the_users(monkeypatch):
    for key in (*stack._SINGLETON_MCA, *stack._LAUNCHER_VARS):
        monkeypatch.delenv(key, raising=False)
    monkeypatch.setenv("OMPI_MCA_pml", "ucx")  # the user's choice stays
    assert stack._singleton_mca() == ["OMPI_MCA_ess_singleton_isolated"]
    assert os.environ["OMPI_MCA_ess_singleton_isolated"] == "1"
    assert os.environ["OMPI_MCA_pml"] == "ucx"
    monkeypatch.delenv("OMPI_MCA_ess_singleton_isolated")
    monkeypatch.setenv("OMPI_COMM_WORLD_RANK", "0")  # under mpirun: nothing is set
    assert stack._singleton_mca() == []
    assert "OMPI_MCA_ess_singleton_isolated" not in os.environ


def test_a_singleton_starts_mpi_and_leaves_no_choice_for_its_children():
    """The keys are set for this process's MPI_Init only: an mpirun it starts inherits none."""
    env = {k: v for k, v in os.environ.items()
           if k not in stack._SINGLETON_MCA and k not in stack._LAUNCHER_VARS}
    code = ("import os; from hybrid_mp.stack import init_petsc; P = init_petsc([]); "
            "from mpi4py import MPI; print(MPI.COMM_WORLD.size, P.COMM_WORLD.getSize(), "
            "sorted(k for k in os.environ if k.startswith('OMPI_MCA_')))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120, check=True).stdout.split(maxsplit=2)
    assert out[:2] == ["1", "1"]
    assert not any(k in out[2] for k in stack._SINGLETON_MCA), out[2]
