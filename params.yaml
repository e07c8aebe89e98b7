# Parameters of every stage. This file is the `default` profile (what `dvc repro` runs).
# Other profiles (profiles/smoke.yaml, profiles/paper.yaml) are overlays: `make profile PROFILE=paper`.
runtime:
  threads: 0             # torch CPU threads (0: torch's default, one per core)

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

data:
  train_steps: 1000000   # transitions in the train context
  test_steps: 200000     # transitions in each test context
  n_envs: 32             # environments stepped side by side
  seed: 0
  agent: rnd
  rnd:                   # URLB RND agent, reduced widths and update ratio for the 2-core CPU
    hidden: 256
    rnd_hidden: 256
    rnd_rep_dim: 512
    lr: 0.0001
    critic_tau: 0.01
    batch_size: 256
    nstep: 3
    discount: 0.99
    update_every: 32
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
  exorl_dir: null        # folder of ExORL's point_mass_maze/rnd/buffer to use as the train dataset
  device: auto
