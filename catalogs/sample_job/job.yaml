# Sample build job: the paper's three parts (§IV-C) and a freeform vane (~100k faces).
# The STLs are made by `tacpat augment sample-parts catalogs/sample_job/parts` (see docs/augment.md);
# stairs, cylinder and cube are small and committed, vane.stl (~5 MB) is generated.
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
