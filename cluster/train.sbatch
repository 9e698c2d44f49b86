#!/bin/bash
# Train under Slurm, one MPI rank per task: the master and, for `-n 4`, four workers.
#
#   cd /path/to/the/repository && sbatch cluster/train.sbatch cartpole_swingup -o pepg -n 4 -t 2
#
# Give --ntasks the -n you train with plus one (here, or `sbatch --ntasks=9 ...` for -n 8); with
# fewer or more tasks the run is the same, on that many workers. Submit from the repository with
# its virtual environment active (sbatch passes the environment on), or set PYTHON.
#SBATCH --job-name=estool
#SBATCH --ntasks=5
#SBATCH --output=%x-%j.out
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
# srun starts every rank on the allocation's nodes; --mpi gives them the PMI that their MPI joins them with
# (without it each task would be a job of its own): pmi2 for MPICH, pmix for Open MPI.
python=${PYTHON:-python}
plugin=$("$python" -c 'import mpi.launch; print(mpi.launch.srun_mpi_plugin())')
exec srun --mpi="$plugin" --kill-on-bad-exit=1 "$python" train.py "$@"
