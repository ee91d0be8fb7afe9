site_name: lidarreg
site_description: Reusable PyTorch layers for learned LiDAR point-cloud registration (RegFormer / RegFormer++)
docs_dir: docs
# docs/make_figures.py (and any other script next to the pages) is not part of the site
exclude_docs: |
  *.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

# `mkdocs build --strict` (tests/test_docs.py) fails on any of these
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: google
            docstring_options:
              # the docstrings give shapes, not types; the signatures carry the annotations
              warn_missing_types: false
            extensions:
              - docs/griffe_docstrings.py:LidarregDocstrings
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_[^_]"]
            show_submodules: false
            merge_init_into_class: true
            docstring_section_style: table

nav:
  - Home: index.md
  - Conventions: conventions.md
  - Ops: ops.md
  - Nearest neighbours: knn.md
  - Projection: projection.md
  - Masks: masks.md
  - Point files: io.md
  - Datasets: datasets.md
  - Simulator: simulator.md
  - Models: models.md
  - Recipes: recipes.md
  - Evaluation: evaluation.md
  - Training: training.md
  - 'Tutorial: your own network': tutorial.md
  - Layers:
      - Patch embedding: embedding.md
      - Point Swin Transformer: swin.md
      - Backbones: backbones.md
      - Bijective association: association.md
      - Cost-volume associations: cost_volume.md
      - Optimal transport: optimal_transport.md
      - Geometry: geometry.md
      - Pose and refinement: refinement.md
      - Pose from correspondences: procrustes.md
      - Coarse pose from BEV structure: bev_search.md
      - Loss: loss.md
  - API reference:
      - lidarreg: api/lidarreg.md
      - lidarreg.layers: api/layers.md
      - lidarreg.models: api/models.md
      - lidarreg.backbones: api/backbones.md
      - lidarreg.testing: api/testing.md
      - lidarreg.geometry: api/geometry.md
      - lidarreg.runtime: api/runtime.md
      - lidarreg.data: api/data.md
      - lidarreg.data.io: api/io.md
      - lidarreg.data.datasets: api/datasets.md
      - lidarreg.data.pairs: api/pairs.md
      - lidarreg.data.augment: api/augment.md
      - lidarreg.data.sim: api/sim.md
      - lidarreg.train: api/train.md
      - lidarreg.evaluation: api/evaluation.md
      - lidarreg.evaluation.metrics: api/metrics.md
      - lidarreg.evaluation.harness: api/harness.md
      - lidarreg.evaluation.odometry: api/odometry.md
      - lidarreg.evaluation.baselines: api/baselines.md
      - lidarreg.evaluation.ground_truth: api/ground_truth.md
      - lidarreg.evaluation.hard_set: api/hard_set.md
      - lidarreg.evaluation.plots: api/plots.md
      - lidarreg.cli: api/cli.md
      - lidarreg_ops: api/lidarreg_ops.md
      - recipes: api/recipes.md
