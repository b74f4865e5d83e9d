"""Build-job augmentation (paper §III-B, last paragraphs): carve each part with its own pattern.

Public API::

    from tacpat.augment import load_manifest, LeaseStore, augment_job, CarveSettings
    job = load_manifest("catalogs/sample_job/job.yaml")
    report = augment_job(job, "out/job", lib.patterns, lib.version, LeaseStore("leases.sqlite"))

One part: :func:`load_part_mesh`, :func:`find_placement`, :func:`carve` (``tacpat.augment.part``).
"""

from tacpat.augment.job import CATALOG_NAME, CATALOG_SCHEMA, JobReport, augment_job, read_catalog
from tacpat.augment.leases import Lease, LeaseStore, lease_store_from_config
from tacpat.augment.manifest import JobManifest, PartInstance, load_manifest
from tacpat.augment.part import (
    CarveResult,
    CarveSettings,
    FaceChoice,
    Placement,
    carve,
    find_placement,
    load_part_mesh,
)

__all__ = [
    "CATALOG_NAME",
    "CATALOG_SCHEMA",
    "CarveResult",
    "CarveSettings",
    "FaceChoice",
    "JobManifest",
    "JobReport",
    "Lease",
    "LeaseStore",
    "PartInstance",
    "Placement",
    "augment_job",
    "carve",
    "find_placement",
    "lease_store_from_config",
    "load_manifest",
    "load_part_mesh",
    "read_catalog",
]
