# Distance family (benchmarks/cfb/distance_study.py): reach top left with a free-standing cup, an L of two 2 cm
# thick, 4 cm long arms whose corner points at the target, its outer corner D from the target on the diagonal
# from the spawn. Every member spawns in the same 4 cm square in the top-left corner, inside the cup's mouth,
# so the straight route runs into the cup's inner corner at every distance and the ball must go round an arm.
# The shape is fixed and only D changes (3, 5, 7, 10 cm); 10 cm is the farthest that keeps the spawn square
# outside the cup and a passage (3.9 cm) between the arms' ends and the outer walls. An overlay on
# params.yaml (it only adds contexts): `make profile PROFILE=distance` runs the whole pipeline on them.
contexts:
  cup_3cm:               # outer corner at (-0.171, 0.171): 2.97 cm from the target
    task: reach_top_left
    spawn: {low: [-0.29, 0.25], high: [-0.25, 0.29]}
    obstacles:
      - {center: [-0.181, 0.191], half_size: [0.01, 0.02]}
      - {center: [-0.191, 0.181], half_size: [0.02, 0.01]}
  cup_5cm:               # outer corner at (-0.185, 0.185): 4.95 cm from the target
    task: reach_top_left
    spawn: {low: [-0.29, 0.25], high: [-0.25, 0.29]}
    obstacles:
      - {center: [-0.195, 0.205], half_size: [0.01, 0.02]}
      - {center: [-0.205, 0.195], half_size: [0.02, 0.01]}
  cup_7cm:               # outer corner at (-0.199, 0.199): 6.93 cm from the target
    task: reach_top_left
    spawn: {low: [-0.29, 0.25], high: [-0.25, 0.29]}
    obstacles:
      - {center: [-0.209, 0.219], half_size: [0.01, 0.02]}
      - {center: [-0.219, 0.209], half_size: [0.02, 0.01]}
  cup_10cm:               # outer corner at (-0.221, 0.221): 10.04 cm from the target
    task: reach_top_left
    spawn: {low: [-0.29, 0.25], high: [-0.25, 0.29]}
    obstacles:
      - {center: [-0.231, 0.241], half_size: [0.01, 0.02]}
      - {center: [-0.241, 0.231], half_size: [0.02, 0.01]}
