# Paper profile: the paper's sizes (Tables 2-4, URLB's RND), for a GPU. Overlay on params.yaml.
data:
  train_steps: 1000000   # the paper's 1M train transitions (Table 2's training dataset size) ...
  train_run_steps: 10000000  # ... a uniform sub-sample of one 10M-step RND run, as ExORL's buffer (data.exorl_dir loads it)
  test_steps: 5000000    # "an RND agent for 5 million timesteps" (Appendix A.2)
  n_envs: 1              # URLB's single-environment loop
  workers: 1
  test_starts: spawn     # RND from the task's spawn, as the paper (Appendix A.2)
  rnd: {hidden: 1024, rnd_hidden: 1024, rnd_rep_dim: 512, batch_size: 1024, update_every: 2, seed_steps: 4000}
seeds: [0, 1, 2, 3, 4]
runtime: {threads: 0}    # every core for one big stage at a time
fb:                      # Table 3 (batch 512, d = 100 and gamma = 0.99 for the maze, 1M updates)
  arch: {z_dim: 100, preprocessor_hidden_dim: 1024, preprocessor_hidden_layers: 2, preprocessor_output_dim: 512,
         f_hidden_dim: 1024, f_hidden_layers: 2, b_hidden_dim: 256, b_hidden_layers: 3, actor_hidden_dim: 1024,
         actor_hidden_layers: 2, b_input: state}
  batch_size: 512
  lr: 0.0001             # the paper's optimiser and targets, pinned here so that a default-profile change never reaches them
  lr_f: null
  lr_b: null
  lr_actor: null
  lr_decay_steps: 0
  lr_decay_to: 0.1
  grad_clamp: null
  init: orthogonal       # the public FB code's init (the paper leaves it open)
  target_heads: min
  standardize_obs: false
  discount: 0.99
  tau: 0.01
  num_steps: 1000000
  log_every: 1000
  eval_every: 20000
  checkpoint_every: 20000
  snapshot_every: 200000
classifiers: {num_steps: 10000}
cfb: {ablation_steps: 10000}
td7:                     # Table 4
  zs_dim: 256
  enc_hidden: 256
  critic_hidden: 256
  actor_hidden: 256
  batch_size: 256
  lr: 0.0003
  target_update_every: 250
  num_steps: 1000000
  log_every: 1000
  eval_every: 5000
  checkpoint_every: 50000
  compile: false         # eager, as the reference; true compiles the update (not timed on a GPU here)
