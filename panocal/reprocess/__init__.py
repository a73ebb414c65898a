"""Offline reprocessing of recorded sessions: every set unwarped, rig-checked and reconstructed.

* :mod:`panocal.reprocess.jobs`: the per-set job (:func:`run_set`), its checksums and ``done.json``;
* :mod:`panocal.reprocess.executors`: in-process, process pool and Dask executors behind one interface;
* :mod:`panocal.reprocess.runner`: the gates (verify, calibrations, layout, rig check), the run, the records;
* :mod:`panocal.reprocess.report`: the per-session HTML report.

The command is ``panocal reprocess`` (:mod:`panocal.cli.reprocess`).
"""

from panocal.reprocess.executors import (DaskExecutor, Executor, ExecutorError, InlineExecutor, ProcessExecutor,
                                         make_executor)
from panocal.reprocess.jobs import ReprocessOptions, SetJob, SetResult, run_set, set_dir
from panocal.reprocess.runner import SessionPlan, SessionRun, plan_session, reprocess

__all__ = ["ReprocessOptions", "SetJob", "SetResult", "run_set", "set_dir", "Executor", "InlineExecutor",
           "ProcessExecutor", "DaskExecutor", "ExecutorError", "make_executor", "SessionPlan", "SessionRun",
           "plan_session", "reprocess"]
