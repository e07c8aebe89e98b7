# Each stage converts its jupytext notebook (.py) to .ipynb and executes it with papermill (kernel `cfb`),
# injecting the stage's params.yaml sections; the executed notebook is kept in reports/.
# Commands run `sh tools/python`, the repository's .venv interpreter, so no activated environment is needed.
# The first stage, `check`, validates all of params.yaml; every other stage depends on its output, so an
# invalid parameter stops `dvc repro` before any stage has removed its previous outputs.
stages:
  check:
    cmd: sh tools/python -m cfb_lib.check params.yaml --out reports/params_check.txt
    deps:
      - tools/python
      - cfb_lib/__init__.py
      - cfb_lib/cfb.py
      - cfb_lib/check.py
      - cfb_lib/classifiers.py
      - cfb_lib/common.py
      - cfb_lib/config.py
      - cfb_lib/codec.py
      - cfb_lib/data.py
      - cfb_lib/envs.py
      - cfb_lib/evaluation.py
      - cfb_lib/fb/__init__.py
      - cfb_lib/fb/training.py
      - cfb_lib/fb/model.py
      - cfb_lib/fb/losses.py
      - cfb_lib/planner.py
      - cfb_lib/rnd.py
      - cfb_lib/td7/__init__.py
      - cfb_lib/td7/agent.py
      - cfb_lib/td7/lap.py
      - cfb_lib/td7/nets.py
      - cfb_lib/td7/training.py
    params:
      - params.yaml:
    outs:
      - reports/params_check.txt:
          cache: false
  collect:
    # one stage per context of params.yaml: a context added there is collected alone
    foreach: ${contexts}
    do:
      cmd: sh tools/python -m cfb_lib.collect ${key} --no-progress
      deps:
        - reports/params_check.txt
        - cfb_lib/__init__.py
        - cfb_lib/collect.py
        - cfb_lib/common.py
        - cfb_lib/config.py
        - cfb_lib/codec.py
        - cfb_lib/data.py
        - cfb_lib/envs.py
        - cfb_lib/long_run.py
        - cfb_lib/rnd.py
        - data/exorl
      params:
        - runtime
        - contexts.${key}
        - env.action_repeat
        - data.train_steps
        - data.train_run_steps
        - data.train_sample_seed
        - data.chunk_steps
        - data.test_steps
        - data.n_envs
        - data.stagger
        - data.test_starts
        - data.seed
        - data.agent
        - data.rnd
        - data.inference_size
        - data.coverage_cell
        - data.random_baseline_steps
        - data.exorl_dir
        - data.device
      outs:
        - data/datasets/${key}.npz
        - data/datasets/${key}_inference.npz
      metrics:
        - metrics/collect/${key}.json:
            cache: false
  data:
    cmd: sh tools/python -m cfb_lib.run_notebook notebooks/01_data.py reports/01_data.ipynb --sections runtime contexts env data
    deps:
      - notebooks/01_data.py
      - reports/params_check.txt
      - cfb_lib/__init__.py
      - cfb_lib/common.py
      - cfb_lib/config.py
      - cfb_lib/codec.py
      - cfb_lib/data.py
      - cfb_lib/envs.py
      - cfb_lib/evaluation.py
      - cfb_lib/planner.py
      - cfb_lib/plots.py
      - cfb_lib/rnd.py
      - data/datasets
      - metrics/collect
    params:
      - runtime
      - contexts
      - env
      - data
    outs:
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
  fb:
    foreach: ${seeds}
    do:
      cmd: sh tools/python -m cfb_lib.run_notebook notebooks/02_fb_pretraining.py reports/02_fb_seed${item}.ipynb --sections runtime env fb evaluation -p seed ${item}
      deps:
        - notebooks/02_fb_pretraining.py
        - reports/params_check.txt
        - cfb_lib/__init__.py
        - cfb_lib/cfb.py
        - cfb_lib/common.py
        - cfb_lib/config.py
        - cfb_lib/codec.py
        - cfb_lib/data.py
        - cfb_lib/envs.py
        - cfb_lib/evaluation.py
        - cfb_lib/fb/__init__.py
        - cfb_lib/fb/training.py
        - cfb_lib/fb/model.py
        - cfb_lib/fb/losses.py
        - cfb_lib/planner.py
        - cfb_lib/plots.py
        - cfb_lib/rnd.py
        - data/datasets/train.npz
      params:
        - runtime
        - env
        - fb
        - evaluation
      outs:
        - data/models/fb/seed${item}.pt
        - reports/02_fb_seed${item}.ipynb:
            cache: false
        - figures/fb_curves_seed${item}.png:
            cache: false
        - figures/fb_curves_seed${item}.pdf:
            cache: false
        - figures/fb_rollouts_seed${item}.png:
            cache: false
        - figures/fb_rollouts_seed${item}.pdf:
            cache: false
      metrics:
        - metrics/fb_seed${item}.json:
            cache: false
      plots:
        - metrics/fb_seed${item}_curve.csv:
            cache: false
            x: step
  classifiers:
    foreach: ${seeds}
    do:
      cmd: sh tools/python -m cfb_lib.run_notebook notebooks/03_classifiers.py reports/03_classifiers_seed${item}.ipynb --sections runtime env contexts classifiers -p seed ${item}
      deps:
        - notebooks/03_classifiers.py
        - reports/params_check.txt
        - cfb_lib/__init__.py
        - cfb_lib/cfb.py
        - cfb_lib/classifiers.py
        - cfb_lib/common.py
        - cfb_lib/config.py
        - cfb_lib/codec.py
        - cfb_lib/data.py
        - cfb_lib/envs.py
        - cfb_lib/evaluation.py
        - cfb_lib/fb/__init__.py
        - cfb_lib/fb/training.py
        - cfb_lib/fb/model.py
        - cfb_lib/fb/losses.py
        - cfb_lib/planner.py
        - cfb_lib/plots.py
        - cfb_lib/rnd.py
        - data/datasets
      params:
        - runtime
        - env
        - contexts
        - classifiers
      outs:
        - data/models/clf/seed${item}
        - reports/03_classifiers_seed${item}.ipynb:
            cache: false
        - figures/clf_delta_r_seed${item}.png:
            cache: false
        - figures/clf_delta_r_seed${item}.pdf:
            cache: false
        - figures/clf_rewards_seed${item}.png:
            cache: false
        - figures/clf_rewards_seed${item}.pdf:
            cache: false
      metrics:
        - metrics/clf_seed${item}.json:
            cache: false
  cfb:
    cmd: sh tools/python -m cfb_lib.run_notebook notebooks/04_cfb_evaluation.py reports/04_cfb_evaluation.ipynb --sections runtime env contexts evaluation cfb classifiers fb seeds train_tasks
    deps:
      - notebooks/04_cfb_evaluation.py
      - reports/params_check.txt
      - cfb_lib/__init__.py
      - cfb_lib/cfb.py
      - cfb_lib/classifiers.py
      - cfb_lib/common.py
      - cfb_lib/config.py
      - cfb_lib/codec.py
      - cfb_lib/data.py
      - cfb_lib/envs.py
      - cfb_lib/evaluation.py
      - cfb_lib/fb/__init__.py
      - cfb_lib/fb/training.py
      - cfb_lib/fb/model.py
      - cfb_lib/fb/losses.py
      - cfb_lib/planner.py
      - cfb_lib/plots.py
      - cfb_lib/rnd.py
      - data/datasets
      - data/models/fb
      - data/models/clf
    params:
      - runtime
      - env
      - contexts
      - evaluation
      - cfb
      - classifiers
      - fb
      - seeds
      - train_tasks
    outs:
      - reports/04_cfb_evaluation.ipynb:
          cache: false
      - figures/cfb_trajectories.png:
          cache: false
      - figures/cfb_trajectories.pdf:
          cache: false
      - figures/cfb_true_delta_r_ceiling.png:
          cache: false
      - figures/cfb_true_delta_r_ceiling.pdf:
          cache: false
    metrics:
      - metrics/cfb_returns.json:
          cache: false
      - metrics/cfb_ablation.json:
          cache: false
      - metrics/cfb_delta_r_weight.json:
          cache: false
  td7:
    foreach: ${seeds}
    do:
      cmd: sh tools/python -m cfb_lib.run_notebook notebooks/05_td7_oracle.py reports/05_td7_seed${item}.ipynb --sections runtime env contexts evaluation td7 train_tasks -p seed ${item}
      deps:
        - notebooks/05_td7_oracle.py
        - reports/params_check.txt
        - cfb_lib/__init__.py
        - cfb_lib/common.py
        - cfb_lib/config.py
        - cfb_lib/codec.py
        - cfb_lib/data.py
        - cfb_lib/envs.py
        - cfb_lib/evaluation.py
        - cfb_lib/planner.py
        - cfb_lib/plots.py
        - cfb_lib/rnd.py
        - cfb_lib/td7/__init__.py
        - cfb_lib/td7/agent.py
        - cfb_lib/td7/lap.py
        - cfb_lib/td7/nets.py
        - cfb_lib/td7/training.py
        - data/datasets
      params:
        - runtime
        - env
        - contexts
        - evaluation
        - td7
        - train_tasks
      outs:
        - data/models/td7/seed${item}:
            persist: true  # finished oracles whose settings, data and code match are reused (adding a context)
        - reports/05_td7_seed${item}.ipynb:
            cache: false
        - figures/td7_curves_seed${item}.png:
            cache: false
        - figures/td7_curves_seed${item}.pdf:
            cache: false
        - figures/td7_rollouts_seed${item}.png:
            cache: false
        - figures/td7_rollouts_seed${item}.pdf:
            cache: false
      metrics:
        - metrics/td7/seed${item}.json:
            cache: false
        - metrics/td7_seconds_seed${item}.json:
            cache: false
      plots:
        - metrics/td7/seed${item}_curves.csv:
            cache: false
  dataset_size:
    cmd: sh tools/python -m cfb_lib.run_notebook notebooks/07_dataset_size.py reports/07_dataset_size.ipynb --sections runtime env contexts evaluation cfb classifiers fb seeds
    deps:
      - notebooks/07_dataset_size.py
      - reports/params_check.txt
      - cfb_lib/__init__.py
      - cfb_lib/cfb.py
      - cfb_lib/classifiers.py
      - cfb_lib/common.py
      - cfb_lib/config.py
      - cfb_lib/codec.py
      - cfb_lib/data.py
      - cfb_lib/dataset_size.py
      - cfb_lib/envs.py
      - cfb_lib/evaluation.py
      - cfb_lib/fb/__init__.py
      - cfb_lib/fb/training.py
      - cfb_lib/fb/model.py
      - cfb_lib/fb/losses.py
      - cfb_lib/planner.py
      - cfb_lib/plots.py
      - cfb_lib/rnd.py
      - cfb_lib/store.py
      - data/datasets
      - data/models/fb
      - metrics/td7
    params:
      - runtime
      - env
      - contexts
      - evaluation
      - cfb
      - classifiers
      - fb
      - seeds
    outs:
      - data/cache/dataset_size:
          persist: true  # finished points are stored and reused: adding a context computes only its own points
      - reports/07_dataset_size.ipynb:
          cache: false
      - figures/cfb_dataset_size.png:
          cache: false
      - figures/cfb_dataset_size.pdf:
          cache: false
    metrics:
      - metrics/cfb_dataset_size.json:
          cache: false
  results:
    cmd: sh tools/python -m cfb_lib.run_notebook notebooks/06_results.py reports/06_results.ipynb --sections env contexts evaluation seeds train_tasks
    deps:
      - notebooks/06_results.py
      - reports/params_check.txt
      - cfb_lib/__init__.py
      - cfb_lib/common.py
      - cfb_lib/config.py
      - cfb_lib/codec.py
      - cfb_lib/data.py
      - cfb_lib/envs.py
      - cfb_lib/evaluation.py
      - cfb_lib/planner.py
      - cfb_lib/plots.py
      - cfb_lib/rnd.py
      - metrics/cfb_returns.json
      - metrics/data.json
      - metrics/td7
    params:
      - env
      - contexts
      - evaluation
      - seeds
      - train_tasks
    outs:
      - reports/06_results.ipynb:
          cache: false
      - results/table1.csv:
          cache: false
      - results/table1.md:
          cache: false
      - results/table1.tex:
          cache: false
      - results/prob_improvement.csv:
          cache: false
      - figures/table1_intervals.png:
          cache: false
      - figures/table1_intervals.pdf:
          cache: false
    metrics:
      - metrics/results.json:
          cache: false
