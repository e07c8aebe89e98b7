# Each stage converts its jupytext notebook (.py) to .ipynb and executes it with papermill (kernel `cfb`),
# injecting the stage's params.yaml sections; the executed notebook is kept in reports/.
stages:
  data:
    cmd: python -m cfb_lib.run_notebook notebooks/01_data.py reports/01_data.ipynb --sections runtime contexts env data
    deps:
      - notebooks/01_data.py
      - cfb_lib/envs.py
      - cfb_lib/planner.py
      - cfb_lib/rnd.py
      - cfb_lib/data.py
      - cfb_lib/plots.py
      - cfb_lib/evaluation.py
    params:
      - runtime
      - contexts
      - env
      - data
    outs:
      - data/datasets
      - reports/01_data.ipynb:
          cache: false
      - figures/fig2_contexts.png:
          cache: false
      - figures/fig2_contexts.pdf:
          cache: false
      - figures/fig3_datasets.png:
          cache: false
      - figures/fig3_datasets.pdf:
          cache: false
    metrics:
      - metrics/data.json:
          cache: false
