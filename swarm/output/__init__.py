"""What a run leaves behind: run directories (:mod:`~swarm.output.rundir`), figures
(:mod:`~swarm.output.plots`, :mod:`~swarm.output.experiment_plots`), Rerun recordings
(:mod:`~swarm.output.recording`, :mod:`~swarm.output.rerun_log`, shared with the live
monitor) and a sweep's ``results.csv`` (:mod:`~swarm.output.results`)."""
