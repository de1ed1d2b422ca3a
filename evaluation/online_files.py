"""Where closed-loop results are stored: the folder inside a training run and the two files in it.

The evaluation writes them (:meth:`evaluation.online.OnlineResults.write`,
:mod:`evaluation.learned_policy`) and the report reads them
(:mod:`reporting.collect`); this module imports nothing, so the report
learns the layout without loading the simulator.
"""

from __future__ import annotations

#: sub-directory of a run directory that holds its online results
ONLINE_DIR = "online"
#: one row per episode (:data:`evaluation.online.EPISODE_COLUMNS`)
EPISODES_FILE = "online_episodes.parquet"
#: the settings, the aggregates and the timing, as JSON
SUMMARY_FILE = "online_summary.json"
#: key of the summary holding the SHA-256 of the episodes file written with it (absent in summaries written before it)
EPISODES_DIGEST_KEY = "episodes_file_sha256"
#: sub-directory of ``ONLINE_DIR`` keeping every evaluation's two files under its settings' key, so that
#: evaluating a run under one setting, then another, then the first again drives its episodes twice, not three times;
#: ``ONLINE_DIR`` itself holds the files of the evaluation asked for last, which the report reads
BY_SETTINGS_DIR = "by_settings"
