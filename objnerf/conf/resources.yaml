# What each job of each profile asks a cluster for (Snakemake's mem_mb, runtime in minutes,
# cpus_per_task), with the measurements they came from: the benchmark: files of a finished run of
# the profile. Made by `python -m objnerf.job_resources results=RESULTS profile=NAME`, which
# rewrites that profile's entry only (objnerf/job_resources.py has the formulas). A job that runs
# out of memory is retried with `attempt` times its mem_mb. A profile without measurements names
# the measured profile whose jobs bound its own (bounded_by). A user's capture (target user_scene)
# is sized as the paper profile: ingest as masks, train_user_object as train, report as report.
margins:
  mem: 1.5
  wrapper_mb: 250
  runtime: 3
  min_mem_mb: 1000
  min_runtime: 5
profiles:
  paper:
    measured_on: AMD EPYC
    date: '2026-12-24'
    rules:
      masks:
        mem_mb: 1000
        runtime: 12
        cpus_per_task: 1
        measured:
          jobs: 2
          max_rss_mb: 203.3
          max_s: 236.2
          median_s: 236.2
          max_cpus_busy: 0.94
      poses:
        mem_mb: 1000
        runtime: 17
        cpus_per_task: 1
        measured:
          jobs: 2
          max_rss_mb: 286.7
          max_s: 323.1
          median_s: 323.1
          max_cpus_busy: 1.19
      render:
        mem_mb: 1300
        runtime: 54
        cpus_per_task: 2
        measured:
          jobs: 1
          max_rss_mb: 652.1
          max_s: 1062.4
          median_s: 1062.4
          max_cpus_busy: 1.83
      train:
        mem_mb: 3200
        runtime: 25
        cpus_per_task: 1
        measured:
          jobs: 1
          max_rss_mb: 1934.6
          max_s: 494.8
          median_s: 494.8
          max_cpus_busy: 0.94
      aggregate:
        mem_mb: 1000
        runtime: 5
        cpus_per_task: 1
        measured: &id001
          jobs: 1
          max_rss_mb: 105.6
          max_s: 2.4
          median_s: 2.4
          max_cpus_busy: 0.83
        taken_from: tiny
      report:
        mem_mb: 1000
        runtime: 5
        cpus_per_task: 1
        measured: &id002
          jobs: 1
          max_rss_mb: 216.8
          max_s: 14.5
          median_s: 14.5
          max_cpus_busy: 0.88
        taken_from: tiny
  smoke:
    bounded_by: paper
    why: the paper profile's rules at 320x240 and 800 steps instead of 640x480 and 2000
  study:
    bounded_by: paper
    why: the paper profile's rules at 320x240 and 1200 steps instead of 640x480 and 2000
  measure:
    bounded_by: paper
    why: the paper profile's rules at 320x240 and 300 steps
  tiny:
    measured_on: AMD EPYC
    date: '2026-12-23'
    rules:
      aggregate:
        mem_mb: 1000
        runtime: 5
        cpus_per_task: 1
        measured: *id001
      masks:
        mem_mb: 1000
        runtime: 5
        cpus_per_task: 1
        measured:
          jobs: 4
          max_rss_mb: 136.0
          max_s: 5.7
          median_s: 5.2
          max_cpus_busy: 0.88
      poses:
        mem_mb: 1000
        runtime: 5
        cpus_per_task: 1
        measured:
          jobs: 3
          max_rss_mb: 133.8
          max_s: 3.9
          median_s: 3.2
          max_cpus_busy: 0.94
      render:
        mem_mb: 1000
        runtime: 5
        cpus_per_task: 1
        measured:
          jobs: 2
          max_rss_mb: 387.1
          max_s: 6.0
          median_s: 6.0
          max_cpus_busy: 0.96
      report:
        mem_mb: 1000
        runtime: 5
        cpus_per_task: 1
        measured: *id002
      train:
        mem_mb: 1000
        runtime: 5
        cpus_per_task: 1
        measured:
          jobs: 8
          max_rss_mb: 372.4
          max_s: 15.6
          median_s: 13.5
          max_cpus_busy: 0.79
