"""A Dask scheduler that submits tdterm's workers as Slurm jobs (dask-jobqueue).

Run on the login node: python examples/slurm_cluster.py, then
tdterm run ... --executor dask --scheduler ADDRESS --checkpoint-dir /shared/tdterm-checkpoints
"""

from dask_jobqueue import SLURMCluster  # PBSCluster for PBS

cluster = SLURMCluster(
    cores=8,
    processes=8,
    memory="32GB",
    walltime="24:00:00",
    job_extra_directives=["--cpus-per-task=8"],
    job_script_prologue=["source ~/tdterm/.venv/bin/activate"],
)
cluster.scale(jobs=10)  # 80 worker processes, one run each at a time
print(cluster.scheduler_address)  # tcp://login01:XXXXX
input("press Enter to stop the cluster\n")
