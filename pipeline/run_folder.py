"""What a run folder holds beside the localizer's caches: the names both the command that
writes a run (`localize`) and the ones that read it back (`train`, `evaluate`) use."""

from __future__ import annotations

from verification.verify import PV_FILE

RUN_INFO = "run.json"  # how the run was made: dataset, format, conf, queries, exclusions
# What a run writes beside its caches; removed when a run starts, so none outlives the run
# that wrote it (a rerun without --pv leaves no results_pv.txt of an earlier one).
RESULTS = (RUN_INFO, "results_inliers.txt", "results_pv.txt", "results.txt",
           "results_all.txt", "queries.jsonl", "metrics.json", "submission.txt", PV_FILE)
