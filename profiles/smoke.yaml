# Smoke profile: tiny sizes so the whole pipeline runs in minutes (tests and CI). Overlay on params.yaml.
data:
  train_steps: 16000
  test_steps: 8000
  n_envs: 8
  rnd: {hidden: 64, rnd_hidden: 64, rnd_rep_dim: 64, batch_size: 64, update_every: 16, seed_steps: 2000}
  inference_size: 2000
  calibration_episodes: 4
runtime:
  threads: 1             # tiny networks: one thread avoids OpenMP spin-waiting on a busy machine
