"""Forward-Backward (FB) behaviour foundation model: the networks, the losses and offline pre-training.

The code lives in three modules, each on top of the ones before it; this package re-exports their names, so
`from cfb_lib import fb; fb.X` is the way in for notebooks, benchmarks and tests:

- `cfb_lib.fb.model`: the networks (F, B, the actor, `FBModel`), acting (`make_policy`, `ACTIONS`) and the
  model files (`save_model`, `load_model`, `train_pieces`);
- `cfb_lib.fb.losses`: the FB measure loss, the orthonormality loss, the actor loss, z sampling (paper
  Appendix B.2.2) and policy smoothing;
- `cfb_lib.fb.training`: `FBConfig`, `FBAgent` (one update), the resumable `train` loop and its run folders.

`TRAINING_CODE` names this package, so the training-code digest of a run covers all three
(`common.code_digest` follows the imports below). This file holds no code of its own (tests/test_dvc_deps.py).
"""

from cfb_lib import common
from cfb_lib.common import EXTENDABLE_KEYS, check_not_longer, get_device, load_checkpoint, save_checkpoint
from cfb_lib.config import from_dict, to_dict
from cfb_lib.fb.losses import actor_loss, fb_measure_loss, ortho_loss, sample_sphere, sample_train_z, smooth_action
from cfb_lib.fb.model import (ACTIONS, GREEDY_GRID, MODEL_FORMAT, PIECE_KEYS, Actor, BackwardMap, FBArch, FBModel,
                              ForwardMap, _require, load_model, make_policy, mlp, orthogonal_init, project_z,
                              save_model, train_pieces)
from cfb_lib.fb.training import (CHECKPOINT_FORMAT, DATA_KEYS, LOSS_NAMES, NEUTRAL, PIECES_FILE, TRAINING_CODE,
                                 FBAgent, FBConfig, _config_diff, _dataset, _flat, config_key, data_fingerprint,
                                 finished_run, run_pieces, stage_run_dir, train, write_curve)

__all__ = ["ACTIONS", "CHECKPOINT_FORMAT", "DATA_KEYS", "EXTENDABLE_KEYS", "GREEDY_GRID", "LOSS_NAMES", "MODEL_FORMAT", "NEUTRAL",
           "PIECES_FILE", "PIECE_KEYS", "TRAINING_CODE", "Actor", "BackwardMap", "FBAgent", "FBArch", "FBConfig",
           "FBModel", "ForwardMap", "actor_loss", "check_not_longer", "common", "config_key", "data_fingerprint", "fb_measure_loss",
           "finished_run", "from_dict", "get_device", "load_checkpoint", "load_model", "make_policy", "mlp", "ortho_loss", "orthogonal_init",
           "project_z", "run_pieces", "sample_sphere", "sample_train_z", "save_checkpoint", "save_model",
           "smooth_action", "stage_run_dir", "to_dict", "train", "train_pieces", "write_curve"]
