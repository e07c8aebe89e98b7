# Smoke profile: tiny sizes so the whole pipeline runs in minutes (tests and CI). Overlay on params.yaml.
data:
  train_steps: 16000
  test_steps: 8000
  n_envs: 8
  workers: 1
  rnd: {hidden: 64, rnd_hidden: 64, rnd_rep_dim: 64, batch_size: 64, update_every: 16, seed_steps: 2000}
  inference_size: 2000
  calibration_episodes: 4
runtime:
  threads: 1             # tiny networks: one thread avoids OpenMP spin-waiting on a busy machine
seeds: [0, 1]           # two seeds: the multi-seed statistics and the Ray sweep are exercised
evaluation: {rollouts: 3, bootstrap_reps: 500, curve_rollouts: 1}
fb:
  arch: {z_dim: 8, preprocessor_hidden_dim: 32, preprocessor_output_dim: 16, f_hidden_dim: 32, b_hidden_dim: 32,
         actor_hidden_dim: 32}
  batch_size: 64
  num_steps: 200
  inference_labels: 1000
  log_every: 50
  eval_every: 100
  checkpoint_every: 100
classifiers: {hidden: 32, batch_size: 64, num_steps: 200, log_every: 50}
cfb: {ablation_noise: [0.0, 1.0], ablation_steps: 100, ablation_labels: [100, 1000], scale_ablation: [0.3, 1.0], oracle_penalties: [1.0, 10.0],
      dataset_sizes: [500]}
td7: {zs_dim: 32, enc_hidden: 32, critic_hidden: 32, actor_hidden: 32, num_steps: 200, log_every: 50,
      eval_every: 100, checkpoint_every: 100, compile: false}
