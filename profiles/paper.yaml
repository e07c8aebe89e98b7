# Paper profile: the paper's sizes (Tables 2-4, URLB's RND), for a GPU. Overlay on params.yaml.
data:
  train_steps: 10000000  # ExORL's RND buffer size (use data.exorl_dir to load the real one)
  test_steps: 5000000    # "an RND agent for 5 million timesteps" (Appendix A.2)
  n_envs: 16
  rnd: {hidden: 1024, rnd_hidden: 1024, rnd_rep_dim: 512, batch_size: 1024, update_every: 2, seed_steps: 4000}
