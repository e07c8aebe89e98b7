"""cfb_lib: a thin library behind the CFB reproduction notebooks.

One module per concept: envs (the maze and its contexts), rnd (the exploration agent), data (datasets),
fb (Forward-Backward), classifiers (DARC context classifiers), cfb (reward relabelling + z inference),
td7 (the offline oracle), evaluation (rollouts and rliable statistics), plots (figures).
"""

__version__ = "0.1.0"
