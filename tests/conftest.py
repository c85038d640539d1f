import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "disable")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

# Small networks and an early start so that 2-episode runs exercise every update path.
SMALL = {
    "sac": {"hidden": 16, "batch_size": 16, "learning_starts": 20},
    "ppo": {"hidden": 16, "n_steps": 64, "minibatch_size": 32, "epochs": 2},
}


@pytest.fixture
def small():
    return SMALL
