"""Studies: seeds x filters x eps crossed into trials, run on Ray, aggregated with intervals.

``sp-gym study run STUDY.yaml --out DIR`` (:func:`sp_gym.study.runner.run_study`) trains and
evaluates every trial of a study file (:mod:`sp_gym.study.spec`) on a local Ray started inside
the command, or on an existing cluster (``--address``); ``sp-gym study report DIR``
(:func:`sp_gym.study.report.write_report`) rebuilds ``study.csv``, ``report.md`` and
``violation_rate.png`` from the trial directories. Ray is imported only when a study runs (the
``distributed`` extra).
"""

from sp_gym.study.spec import Study, StudyError, Trial, load_study, parse_study

__all__ = ["Study", "StudyError", "Trial", "load_study", "parse_study"]
