"""Studies: a whole experiment (arms x seeds, their evaluations, the
baselines' VAEs) from one study file, run as ``coral`` CLI jobs on a local
pool or a Ray cluster, resumable, then reported and collected.

    spec         the study file (configs/studies/*.toml)
    jobs         expansion into jobs, their state (DIR/jobs/<job>/job.json), one attempt
    driver       dependencies, blocked jobs, Ctrl-C
    local        the local pool of N worker processes
    ray_backend  the same jobs as Ray tasks
    collect      status table, report glue, copying the small files
"""
