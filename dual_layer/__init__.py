"""What the scripts share, written once (as CleanRL keeps `cleanrl_utils/`):

  - `run`: a training run's folder, files, stop signals, log and provenance; the flag checks;
  - `policy`: the networks, the expert and selector files, the stacked experts, the dual-layer
    step;
  - `routes`: Table 4's evaluation routes, their rollout (MJX or plain MuJoCo) and statistics;
  - `render`: the offscreen pictures of the robot on a map.

No script imports another script: each imports these and the ground below them (`terrain`,
`go1_env`).
"""

import os


def deterministic_gpu_ops() -> None:
    """Add XLA's deterministic GPU ops to XLA_FLAGS (unless XLA_FLAGS names them already), so that
    an evaluation repeats bit for bit on a GPU too: MJX's scatter-adds then sum in a fixed order
    instead of with atomic additions. Call it before JAX starts; training leaves them off."""
    if "xla_gpu_deterministic_ops" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = " ".join(filter(None, (os.environ.get("XLA_FLAGS"),
                                                         "--xla_gpu_deterministic_ops=true")))
