# Reward-breadth profile (docs/reward_study.md): the dense reward with a 40 cm gaussian margin instead of
# 5 cm. Of the seven reward forms of the study it is the closest to the paper's Table 1 (mean |ours - paper|
# 209 against 372 for the default, over the FB and CFB numbers), by its CFB column; its test-context FB row
# is 270-560 above the paper's. An overlay on params.yaml: `make profile PROFILE=reward_dense04`. TD7 trains on
# rewards, so its oracles re-train under it; FB's pretraining is reward-free and is reused.
env:
  reward: dense
  dense_margin: 0.4
