"""cfb_lib: a thin library behind the CFB reproduction notebooks.

One module per concept, a package per family: envs (the maze and its contexts), rnd (the exploration agent),
data (datasets and the collector), long_run (a uniform sub-sample of one long RND run, the paper's train data),
collect (the collect stages), fb/ (Forward-Backward: model, losses, training), classifiers (DARC context
classifiers), cfb (reward relabelling + z inference), td7/ (the offline oracle: nets, LAP, agent, training),
planner (the achievable-return reference), evaluation (rollouts and rliable statistics), plots (figures);
the pipeline's plumbing: common, config, check, store, sweep, run_notebook, compare, dataset_size.
"""

__version__ = "0.1.0"
