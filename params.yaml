# Parameters of every stage. This file is the `default` profile (what `dvc repro` runs).
# Other profiles (profiles/smoke.yaml, profiles/paper.yaml) are overlays: `make profile PROFILE=paper`.
runtime:
  threads: 1             # torch CPU threads (0: torch's default, one per core); 1: two stages side by side beat one with 2 threads (README)

contexts:
  train:
    task: null
    obstacles: []
  top_left:
    task: reach_top_left
    obstacles:
      - {center: [-0.17, 0.235], half_size: [0.01, 0.065]}
      - {center: [-0.205, 0.17], half_size: [0.035, 0.01]}
  top_middle:
    task: reach_top_right
    obstacles:
      - {center: [0.0, 0.24], half_size: [0.02, 0.06]}
  middle_right:
    task: reach_bottom_right
    obstacles:
      - {center: [0.24, 0.0], half_size: [0.06, 0.02]}

env:
  reward: dense          # dense | sparse | linear (see docs/deviations.md)
  dense_margin: 0.05     # gaussian margin (m) of the dense reward
  action_repeat: 1       # physics steps each decision is held, rewards summed (1: the paper's; docs/fb_study.md lever screen)

data:
  train_steps: 1000000   # transitions in the train dataset
  train_run_steps: null  # physics steps of the RND run it is a uniform sub-sample of (paper: 10M, ExORL's; null: the first train_steps of a run)
  train_sample_seed: 42  # seed of that sub-sample (and of ExORL's buffer under exorl_dir; the authors' loader: 42)
  chunk_steps: 1000000   # physics steps per chunk of a long run: statistics in metrics/, a checkpoint
  test_steps: 400000     # transitions in each test context
  n_envs: 32             # environments stepped side by side
  stagger: true          # their episodes start at evenly spread phases (false: lock-step)
  test_starts: free      # test-context episodes start anywhere in the reachable free space (paper: spawn; docs/deviations.md)
  workers: 2             # collections run side by side, one process and one torch thread each
  seed: 0
  agent: rnd
  rnd:                   # URLB RND agent, reduced widths, batch and update ratio for the 2-core CPU
    hidden: 128
    rnd_hidden: 128
    rnd_rep_dim: 512
    lr: 0.0001
    critic_tau: 0.01
    batch_size: 128
    nstep: 3
    discount: 0.99
    update_every: 8
    seed_steps: 4000
    replay_size: 1000000
    stddev: 0.2
    stddev_clip: 0.3
    rnd_scale: 1.0
    obs_clip: 5.0
  inference_size: 10000  # dynamics-inference sub-sample of each test context
  calibration_episodes: 20
  coverage_cell: 0.02
  random_baseline_steps: -1
  exorl_dir: null        # ExORL's point_mass_maze/rnd buffer (a folder inside data/exorl/) as the train dataset
  device: auto

seeds: [0, 1, 2]         # seeds of FB, classifiers and TD7 (the paper: 5; three on the 2-core CPU)
train_tasks: [reach_top_left, reach_top_right, reach_bottom_right]  # train-context rows of Table 1

evaluation:
  rollouts: 10           # episodes per (method, seed, context, task)
  bootstrap_reps: 50000
  bootstrap_seed: 0
  eval_seed: 10000       # environment seed of the first evaluation episode
  curve_rollouts: 5      # episodes per task of the periodic evaluations in learning curves
  fb_action: null        # how FB and CFB act: actor | average | greedy (null: the model's default; docs/fb_study.md)

fb:                      # Forward-Backward (paper: Table 3 = profiles/paper.yaml); reduced widths and steps (docs/fb_study.md)
  arch:
    z_dim: 100
    preprocessor_hidden_dim: 128
    preprocessor_hidden_layers: 2
    preprocessor_output_dim: 128
    f_hidden_dim: 128
    f_hidden_layers: 2
    b_hidden_dim: 128
    b_hidden_layers: 3
    actor_hidden_dim: 128
    actor_hidden_layers: 2
    b_input: state       # state (the paper) | position (B sees x, y only)
    fourier_freqs: []    # cycles per metre of sin/cos features of x and y added to every network's input ([]: raw, the paper's)
  lr: 0.0003             # paper 1e-4 (docs/fb_study.md)
  lr_f: null             # per-network learning rates (null: lr)
  lr_b: null
  lr_actor: null
  actor_ema: 0.0         # Polyak coefficient of an averaged actor used for acting (0: off, the paper's)
  actor_every: 1         # one actor step every this many F/B steps (1: the paper's)
  actor_steps: 1         # actor steps per actor update (1: the paper's)
  lr_decay_steps: 0      # cosine decay of every lr over this many updates, then held (0: constant, the paper's; docs/fb_study.md trial 8)
  lr_decay_to: 0.1       # lr multiplier reached at lr_decay_steps
  grad_clamp: null       # clamp each gradient element to +-grad_clamp (null: off)
  init: orthogonal       # default (PyTorch) | orthogonal (orthogonal weights, zero biases, as the public FB code)
  target_heads: mean     # FB target over the two F heads: min (the paper) | mean (the actor keeps the min; docs/fb_study.md trial 12)
  standardize_obs: false # networks see z-scored observations (statistics of the train data; the paper: raw)
  batch_size: 256
  discount: 0.99
  tau: 0.005              # paper 0.01; a slower target halves the late decay at this budget (docs/fb_study.md trial 10)
  ortho_coef: 1.0
  z_mix_ratio: 0.5
  policy_noise: 0.2
  noise_clip: 0.3
  num_steps: 300000      # trained across several sittings from the stored checkpoints (docs/fb_study.md)
  inference_labels: 10000
  log_every: 500
  eval_every: 10000
  checkpoint_every: 5000
  snapshot_every: 60000  # model_<update>.pt kept in the run folder: the true-Δr ceiling test against updates
  bf16: false
  device: auto

classifiers:             # DARC context classifiers (Table 2)
  hidden: 256
  layers: 2
  lr: 0.0003
  batch_size: 256
  num_steps: 10000
  max_train_transitions: 1000000
  noise_std: 1.0         # in standardised units (see docs/deviations.md)
  standardize: true
  device: auto
  log_every: 100

cfb:
  delta_r_scale: 1.0
  ablation_context: top_left
  ablation_noise: [0.0, 0.1, 1.0]
  ablation_steps: 3000
  ablation_labels: [1000, 10000, 100000]
  oracle_penalties: [0.1, 0.3, 1.0, 10.0, 100.0]  # diagnostic ceiling: Δr = -penalty from the true test dynamics (not the paper's method)
  scale_ablation: [0.1, 0.3, 1.0, 3.0, 10.0, 100.0]  # delta_r_scale values of the Δr-weight ablation (every test context)
  dataset_sizes: [1000, 3000, 10000, 30000, 100000]  # |d_c| of the dataset-size study (stage dataset_size)
  workers: 2             # dataset-size points side by side, one process and one torch thread each

td7:                     # offline TD7 oracle (Table 4 = profiles/paper.yaml); reduced widths and steps
  batch_size: 256
  discount: 0.99
  target_update_every: 250 # the paper's: steadier and higher than 25 in every cell that scores at 64k updates (docs/td7_study.md)
  target_policy_noise: 0.2
  noise_clip: 0.5
  policy_freq: 2
  alpha: 0.4
  min_priority: 1.0
  bc_lambda: 0.1
  zs_dim: 128
  enc_hidden: 128
  critic_hidden: 128
  actor_hidden: 128
  lr: 0.0003
  num_steps: 96000       # at least 96k: no scoring curve is flat at 64k (docs/td7_study.md); raising it continues the stored runs
  log_every: 1000
  eval_every: 4000
  checkpoint_every: 8000
  device: auto
  compile: true          # torch.compile the update: 1.5x on one AMD EPYC thread after ~1 min of compiling (docs/td7_study.md); shares the eager run's folder
