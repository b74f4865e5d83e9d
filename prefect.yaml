# The line's three deployments (docs/flows.md). One file for both ways of running them:
# - one machine:  `make serve` (prefect server + flows/serve.py serving these deployments, schedules
#                 included; flows/serve.py reads this file);
# - several:      `prefect deploy --all` against a shared Prefect server (PostgreSQL), then a
#                 `prefect worker start --pool tacpat-line` on every machine with a checkout
#                 (TACPAT_HOME = its path), see docs/flows.md "Past one machine".
name: tacpat
prefect-version: 3.9.4

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $TACPAT_HOME }}"

deployments:
  - name: nightly
    entrypoint: flows/expand.py:expand_library
    description: "Nightly library expansion: K more patterns with the incremental delta(S) check, then the library report."
    tags: [library]
    parameters:
      k: 1000
      report: true
    schedules:
      - cron: "0 2 * * *"          # every night at 02:00
        timezone: UTC
        active: true
    work_pool:
      name: tacpat-line

  - name: build-job
    entrypoint: flows/augment.py:augment_build_job
    description: "Augment one MJF build job (manifest path as parameter); parts in parallel on flows.task_runner."
    tags: [augment]
    work_pool:
      name: tacpat-line

  - name: operator
    entrypoint: flows/sort_and_pack.py:sort_and_pack
    description: "Sort and pack a printed job in the cell (job id as parameter). One run per cell at a time."
    tags: [cell]
    work_pool:
      name: tacpat-line
