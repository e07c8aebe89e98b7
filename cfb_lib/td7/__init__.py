"""Offline TD7 (Fujimoto et al. 2023): the oracle baseline, trained directly on each test-context dataset.

TD7 = TD3 + SALE state / state-action embeddings + LAP prioritised replay + value clipping, and, offline,
a TD3+BC behaviour-cloning term in the actor loss. The networks, losses and update order follow the
public reference implementation (sfujim/TD7, commit c1c280d, as used by the paper, Appendix B.3 and
Table 4); the defaults of `TD7Config` are its hyper-parameters. One update (`TD7Agent.update`) is:

1. Sample a batch with LAP: P(i) ∝ p_i, p_i = max(max_k |δ_k,i|, min_priority)^α, all p_i = 1 at load.
2. Encoder: MSE(g(f(s), a), f(s').detach()) with the live encoder (f, g).
3. Critic: y = r + not_done·γ·clip(min_k Q̄_k(s', a'), min_target, max_target) with
   a' = clamp(π̄(s') + clip(N(0, σ²), ±c), ±1); the targets use the fixed-TARGET encoder, the online
   critic the FIXED encoder; LAP-Huber loss. Then p of the sampled rows is set from |δ|.
4. Actor, every `policy_freq` updates: -mean(Q) + λ·mean|Q|.detach()·MSE(π(s), a_data) (TD3+BC).
5. Every `target_update_every` updates: hard copies actor -> target, critic -> target,
   fixed encoder -> fixed-target encoder, live encoder -> fixed encoder; the running [min, max] of all
   targets seen becomes the value-clipping range; the max priority is reset to the buffer max.

Deviations from the reference (all recorded in the report of the artifact):

- Sampling draws from a two-level (blocked) cumsum + searchsorted in float64 instead of one float32
  cumsum over the whole buffer. The distribution is the same (∝ p, up to rounding), but a float32
  cumsum over the 5-10 M rows of the maze datasets quantises the per-row mass (spacing ≈ 0.5-1 at
  1e7 while p ∈ [1, ~3]), and the blocked version costs O(B·K + N/K) per update instead of O(N).
- When one row is sampled twice in a batch, its new priority is the larger of the two |δ|-priorities
  (`scatter_reduce` amax) instead of whichever write lands last, so CUDA runs stay deterministic.
- Only the running min / max of the targets is kept as tensors (no `float()` sync per update);
  the values are the reference's: the range is the min / max of ALL targets seen so far, never reset,
  and it becomes active at the next target update (until the first one it is [0, 0]).

Speed (the same numbers up to float rounding; `benchmarks/td7/td7_update.py --baseline-rev` times the change):
fused Adam, stepped through `adam_step` on gradients from torch.autograd.grad, with one call for the
encoder and the critic (nothing between the encoder's gradient and the critic's step reads the live
encoder); AvgL1Norm with a hand-written backward; layers on concatenated inputs as sums of per-input
products (`_linear_cat`: no input gradient for the frozen z_s, z_sa); ELU in place, and without gradients
as max(x, exp(min(x, 0)) - 1) instead of the costlier expm1. With `compile: true`, the encoder, target and
critic computations form one compiled graph and the actor loss another (torch.compile fuses the element-wise
work; the matrix products stay MKL's): 1.2x over eager on one CPU thread, after about a minute of compiling
per process, with float-rounding differences only (tests/test_td7.py).

Randomness (initialisation, batches, target-policy noise) comes from the seed and a checkpointed
torch.Generator, so an interrupted and resumed `train` ends with exactly the parameters of an
uninterrupted run on the same device.

The code lives in four modules, each on top of the ones before it; this package re-exports their names, so
`from cfb_lib import td7; td7.X` is the way in for notebooks, benchmarks and tests:

- `cfb_lib.td7.nets`: the SALE encoder, the twin critic and the actor, with AvgL1Norm, ELU and `_linear_cat`;
- `cfb_lib.td7.lap`: LAP replay (`LAPBuffer`), the LAP-Huber loss and priority, value clipping (`ValueClip`),
  and the checks and fingerprint of the arrays TD7 trains on;
- `cfb_lib.td7.agent`: `TD7Config`, the TD3+BC actor loss, the fused-Adam step and `TD7Agent` (one update);
- `cfb_lib.td7.training`: saving and loading oracles (`oracle_key`, `save_agent`, `load_agent`), the runs of a
  `td7@<seed>` stage, `train` and `finished_oracle`.

`TRAINING_CODE` names this package, so the training-code digest of an oracle covers all four
(`common.code_digest` follows the imports below). This file holds no code of its own (tests/test_dvc_deps.py).
"""

from __future__ import annotations

from cfb_lib import common
from cfb_lib.common import load_checkpoint, save_checkpoint
from cfb_lib.td7.agent import (_NETS, _OPTIMS, TD7Agent, TD7Config, _fused_layout, adam_step,
                               td3_bc_actor_loss)
from cfb_lib.td7.lap import (_KEYS, LAPBuffer, ValueClip, _check_data, clip_value, data_fingerprint, lap_huber,
                             lap_priority)
from cfb_lib.td7.nets import (Actor, AvgL1Norm, Critic, Encoder, _AvgL1Norm, _CriticHead, _elu, _linear_cat,
                              avg_l1_norm)
from cfb_lib.td7.training import (_AGENT_FORMAT, _AGENT_FORMATS, _FORMAT, LOSS_NAMES, TRAINING_CODE, _config_diff,
                               _config_dict, _half, _raise_if_bad, _write_curve, agent_key, finished_oracle,
                               labelled_arrays, load_agent, make_policy, oracle_key, save_agent, stage_run_dir,
                               stage_runs, train)

__all__ = ["LOSS_NAMES", "TRAINING_CODE", "Actor", "AvgL1Norm", "Critic", "Encoder", "LAPBuffer", "TD7Agent",
           "TD7Config", "ValueClip", "adam_step", "agent_key", "avg_l1_norm", "clip_value", "common",
           "data_fingerprint", "finished_oracle", "labelled_arrays", "lap_huber", "lap_priority", "load_agent",
           "load_checkpoint", "make_policy", "oracle_key", "save_agent", "save_checkpoint", "stage_run_dir",
           "stage_runs", "td3_bc_actor_loss", "train"]
