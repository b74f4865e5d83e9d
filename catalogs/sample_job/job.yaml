# Sample build job: the paper's three parts (§IV-C) and a freeform guide vane (4,706 faces).
# All four STLs are committed (tacpat.sample_parts.write_sample_job_parts made them), so
# `tacpat augment catalogs/sample_job/job.yaml --out DIR` works on a fresh checkout.
job: SAMPLE-0001
parts:
  - id: stairs
    stl: parts/stairs.stl
    quantity: 1
    order: PAPER-IVC
    destination: BOX-STAIRS        # L48.5 x W22.3 hole
  - id: cylinder
    stl: parts/cylinder.stl
    quantity: 1
    order: PAPER-IVC
    destination: BOX-CYLINDER      # D31.5 hole
  - id: cube
    stl: parts/cube.stl
    quantity: 2
    order: PAPER-IVC
    destination: BOX-CUBE          # 31.6 mm hole
  - id: vane
    stl: parts/vane.stl
    quantity: 1
    order: DEMO-FREEFORM
    destination: BOX-VANE
