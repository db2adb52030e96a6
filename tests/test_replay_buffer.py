"""The replay buffer."""

from __future__ import annotations

import torch

torch.manual_seed(0)


def test_replay_buffer_checkpoint_keeps_order_across_capacities():
    from training.algo.buffer import ReplayBuffer

    small = ReplayBuffer(3, 1, 1, torch.device("cpu"))
    for i in range(5):  # wraps: holds 2, 3, 4
        small.add([i], [0.0], float(i), [i], False)
    bigger = ReplayBuffer(10, 1, 1, torch.device("cpu"))
    bigger.load_state_dict(small.state_dict())
    bigger.add([5], [0.0], 5.0, [5], False)
    assert bigger.reward[: bigger.size].tolist() == [2.0, 3.0, 4.0, 5.0]
    tiny = ReplayBuffer(2, 1, 1, torch.device("cpu"))
    tiny.load_state_dict(small.state_dict())
    assert tiny.reward.tolist() == [3.0, 4.0] and tiny.position == 0
