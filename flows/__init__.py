"""The line as Prefect flows, one short file per flow (docs/flows.md).

- ``flows.expand``: nightly library expansion (``expand_library``)
- ``flows.augment``: build-job augmentation (``augment_build_job``)
- ``flows.sort_and_pack``: the operator's sort-and-pack run of a printed job (``sort_and_pack``)
- ``flows.line``: the three in a row on the simulated cell (``make demo``)
- ``flows.serve``: a long-running process serving the three deployments of ``prefect.yaml``
"""
