site_name: sidechannel
site_description: CNNs with side-channel inputs, a reproduction of Zhou & Hauser (ICRA 2017)
repo_name: sidechannel
docs_dir: docs
site_dir: build/site
strict: true

# A broken link or anchor fails the build (`mkdocs build --strict`, run by `make test`).
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

# The results pages show the figures committed under results/ (outside docs_dir): the hook
# copies each figure a page shows into the site, and a missing one fails the strict build.
hooks:
  - docs/hooks/results_figures.py
exclude_docs: |
  hooks/
# Long commands wrap, wide tables fit the column.
extra_css:
  - assets/extra.css

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            # The docstrings are free-form prose and tables (spec tables, layouts), not
            # Google/NumPy sections: render them as Markdown, parse no sections.
            docstring_style: null
            heading_level: 1
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_submodules: false
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: false
            show_if_no_docstring: false
            filters: ["!^_"]

nav:
  - Home: index.md
  - Guides:
      - Problems: guides/problems.md
      - The TX90L robot: guides/robot.md
      - Architectures: guides/architectures.md
      - Training and recipes: guides/training.md
      - Comparisons and Ray: guides/comparisons.md
      - Tuning: guides/tuning.md
      - Using a model: guides/using-a-model.md
      - Your own training loop: guides/own-loop.md
      - Your own data and plugins: guides/own-data.md
      - Speed: guides/speed.md
      - Dataset files: guides/dataset-files.md
  - Results:
      - results/index.md
      - Table II on a CPU: results/table2.md
      - Table II at the fast preset: results/table2-fast.md
      - Table II at the long preset: results/table2-long.md
      - 2D Block at a longer budget: results/long-runs.md
      - The calibrated variants: results/paperbase.md
      - "The plateaus explained: Simulation, Col Arm": results/plateaus.md
      - "Col 2D V: a point map along the ray": results/ray-map.md
      - Every architecture: results/beyond-the-paper.md
      - Training recipes: results/recipes.md
      - Tuning against comparing: results/tune.md
      - A learned checker in a planner: results/planner.md
  - Development: development.md
  - Reference:
      # One page per public module, each a single `::: module` line (models, problems, predict
      # and export with a usage example above it). This list is the one place to update when
      # modules move.
      - sidechannel.models:
          - build_model and the registry: reference/models.md
          - baseline: reference/models/baseline.md
          - activation: reference/models/activation.md
          - mixin: reference/models/mixin.md
          - stack: reference/models/stack.md
          - kernel: reference/models/kernel.md
          - activation_deconv: reference/models/activation_deconv.md
          - hybrid: reference/models/hybrid.md
          - compact_stack: reference/models/compact_stack.md
          - film: reference/models/film.md
          - coordconv: reference/models/coordconv.md
          - base: reference/models/base.md
          - spec: reference/models/spec.md
          - blocks: reference/models/blocks.md
          - registry: reference/models/registry.md
          - summary: reference/models/summary.md
      - sidechannel.problems: reference/problems.md
      - sidechannel.robots: reference/robots.md
      - sidechannel.config: reference/config.md
      - sidechannel.train: reference/train.md
      - sidechannel.normalize: reference/normalize.md
      - sidechannel.experiments.compare: reference/compare.md
      - sidechannel.experiments.reproduce: reference/reproduce.md
      - sidechannel.experiments.equal_time: reference/equal_time.md
      - sidechannel.experiments.launch: reference/launch.md
      - sidechannel.experiments.report: reference/report.md
      - sidechannel.experiments.recipes: reference/recipes.md
      - sidechannel.experiments.scaling: reference/scaling.md
      - sidechannel.experiments.probe: reference/probe.md
      - sidechannel.experiments.tune: reference/tune.md
      - sidechannel.experiments.tune_space: reference/tune_space.md
      - sidechannel.experiments.tune_report: reference/tune_report.md
      - sidechannel.deploy.predict: reference/predict.md
      - sidechannel.deploy.export: reference/export.md
      - sidechannel.deploy.planner: reference/planner.md
      - sidechannel.data: reference/datasets.md
      - sidechannel.batches: reference/batches.md
      - sidechannel.runs: reference/runs.md
      - sidechannel.stats: reference/stats.md
      - sidechannel.streams: reference/streams.md
      - sidechannel.tasks: reference/tasks.md
      - sidechannel.precision: reference/precision.md
      - sidechannel.experiments.plots: reference/plots.md
      - sidechannel.plugins: reference/plugins.md
      - sidechannel.checkpoints: reference/checkpoints.md
      - sidechannel.outputs: reference/outputs.md
      - sidechannel.fsio: reference/fsio.md
      - sidechannel.heap: reference/heap.md
      - sidechannel.machine: reference/machine.md
      - sidechannel.processes: reference/processes.md
      - sidechannel.figures: reference/figures.md
      - sidechannel.errors: reference/errors.md
      - sidechannel.limits: reference/limits.md
      - sidechannel.options: reference/options.md
