"""What the scripts share, written once (as CleanRL keeps `cleanrl_utils/`):

  - `run`: a training run's folder, files, stop signals, log and provenance; the flag checks;
  - `policy`: the networks, the expert and selector files, the stacked experts, the dual-layer
    step;
  - `routes`: Table 4's evaluation routes, their rollout (MJX or plain MuJoCo) and statistics;
  - `render`: the offscreen pictures of the robot on a map.

No script imports another script: each imports these and the ground below them (`terrain`,
`go1_env`).
"""
