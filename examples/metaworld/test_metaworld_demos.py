"""Unit tests of the demo recorder's execution noise (numpy only: no Meta-World or MuJoCo)."""

import numpy as np
import pytest

from metaworld_demos import ExecutionNoise


def expert_actions(n):
    rng = np.random.default_rng(7)
    a = rng.uniform(-1.0, 1.0, (n, 4)).astype(np.float32)
    a[::4, :3] = 1.0  # saturated steps, as the scripted experts' clipped P-controllers give
    return a


def test_zero_noise_executes_the_expert_action():
    noise = ExecutionNoise(0.0, 3, 0, 0, 0)
    for t, a in enumerate(expert_actions(10)):
        np.testing.assert_array_equal(noise(t, a), a)


def test_noise_is_held_clipped_and_leaves_the_gripper_and_the_label_alone():
    noise = ExecutionNoise(0.3, 3, 1, 5, 0)
    actions = expert_actions(12)
    labels = actions.copy()
    offsets = []
    for t, a in enumerate(actions):
        out = noise(t, a)
        assert out[3] == a[3]
        assert np.all(np.abs(out[:3]) <= 1.0)
        offsets.append(noise.offset.copy())
        if not np.any(np.abs(a[:3] + noise.offset) > 1.0):
            np.testing.assert_allclose(out[:3], a[:3] + noise.offset, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(actions, labels)  # the stored label is never modified
    for t in range(12):
        same = np.array_equal(offsets[t], offsets[t - t % 3])
        assert same, f"step {t}: the offset changed inside its hold window"
    assert not np.array_equal(offsets[0], offsets[3]), "the offset is redrawn after `hold` steps"


def test_each_placement_has_its_own_reproducible_stream():
    a = expert_actions(6)
    run = lambda task, placement: np.stack([n(t, x) for n in [ExecutionNoise(0.3, 2, task, placement, 0)]
                                            for t, x in enumerate(a)])
    np.testing.assert_array_equal(run(2, 4), run(2, 4))
    assert not np.array_equal(run(2, 4), run(2, 5))
    assert not np.array_equal(run(2, 4), run(3, 4))


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="hold >= 1"):
        ExecutionNoise(0.3, 0, 0, 0, 0)
    with pytest.raises(ValueError, match="std must be >= 0"):
        ExecutionNoise(-0.1, 3, 0, 0, 0)
