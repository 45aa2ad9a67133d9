site_name: lmdp
site_description: Linearly-solvable Markov decision processes, their multitask composition and hierarchies.
docs_dir: docs
site_dir: build/site
theme:
  name: readthedocs
  navigation_depth: 3

markdown_extensions:
  - toc:
      permalink: true
  - admonition
  - tables
  - fenced_code
  - def_list

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            show_source: false
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            heading_level: 2
            extensions:
              - docs/griffe_rst.py

exclude_docs: |
  griffe_rst.py
  # Pages of modules being written; to publish one, delete its line here and add it to nav.

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn

nav:
  - Home: index.md
  - Tutorial: tutorial.md
  - The essay and the API: essay.md
  - Running on a cluster: cluster.md
  - API reference:
      - Overview: api/index.md
      - LMDP model: api/model.md
      - Solvers: api/solve.md
      - Policies: api/policy.md
      - Finite horizon: api/horizon.md
      - Convergence rate: api/convergence.md
      - Multitask LMDPs: api/multitask.md
      - Hierarchical LMDPs: api/hierarchy.md
      - Changing environments: api/changes.md
      - Beyond the essay: api/beyond.md
      - MDPs and planning: api/mdp.md
      - Markov chains: api/markov.md
      - Domains: api/domains.md
      - Learning: api/learning.md
      - Experiments: api/experiments.md
      - Figures: api/plot.md
      - Gymnasium environments: api/envs.md
      - Gymnasium models: api/interop.md
      - MDP embedding: api/embed.md
      - Saving and loading: api/io.md
      - Distributed presolves: api/distributed.md
      - Errors and warnings: api/errors.md
