"""The study on an existing Dask cluster (``--scheduler``): a LocalCluster started here gives the
same results and tables as the local process pool, a second run resumes from the cache, and a
failed job cancels the rest and leaves the cluster empty."""

import time

import numpy as np
import pytest

from common.errors import ConfigError
from orchestration import study, study_runs
from orchestration.study_tables import fusion_table, improvement_table

distributed = pytest.importorskip("distributed")

CFG = study.StudyConfig(sizes=(5,), sequences=1, T=30, every=10)


def _comparable(results: dict) -> dict:
    # solve_times are wall-clock times of the solver, the only part of a job that is not deterministic
    return {name: {k: v for k, v in m.items() if k != "solve_times"} for name, m in results.items()}


@pytest.mark.slow  # about 12 s on 2 shared cores: a process pool, then a 2-worker cluster
def test_dask_cluster_gives_the_process_pools_tables_and_resumes(tmp_path):
    pool = study_runs.run_all(CFG, tmp_path / "pool", workers=2, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        dask = study_runs.run_all(CFG, tmp_path / "dask", progress=False, scheduler=cluster.scheduler_address)
        assert set(dask) == set(pool) == {j.name for j in study_runs.jobs(CFG)}
        np.testing.assert_equal(_comparable(dask), _comparable(pool))
        for kind in CFG.kinds:
            np.testing.assert_equal(improvement_table(dask, CFG, kind), improvement_table(pool, CFG, kind))
        np.testing.assert_equal(fusion_table(dask, CFG), fusion_table(pool, CFG))

        runs = tmp_path / "dask" / "runs"
        before = {p: p.stat().st_mtime_ns for p in runs.glob("*.sqlite")}
        assert len(before) == len(pool)
        again = study_runs.run_all(CFG, tmp_path / "dask", progress=False, scheduler=cluster.scheduler_address)
        assert {p: p.stat().st_mtime_ns for p in runs.glob("*.sqlite")} == before  # no job ran again
        np.testing.assert_equal(_comparable(again), _comparable(dask))

        # a job that fails on a worker: its error comes back, the other jobs' futures are cancelled
        # (the cluster holds no task afterwards) and the cache is untouched
        bad = study.StudyConfig(sizes=(5,), sequences=1, T=30, every=10, strategies=("bogus",) + CFG.strategies)
        with pytest.raises(ConfigError, match="reconfig.strategy"):
            study_runs.run_all(bad, tmp_path / "dask", progress=False, scheduler=cluster.scheduler_address)
        deadline = time.monotonic() + 10
        while cluster.scheduler.tasks and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not cluster.scheduler.tasks
        assert {p: p.stat().st_mtime_ns for p in runs.glob("*.sqlite")} == before
