"""Unit tests of the Meta-World <-> videovla action mapping and task table (numpy only: no MuJoCo,
no Meta-World import, so any python with numpy runs them). .ci/run runs them with pytest:

    python -m pytest -q examples/metaworld           # or: python -m unittest examples/metaworld/test_metaworld_common.py
"""

import pathlib
import sys
import unittest

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import metaworld_common as C  # noqa: E402


class ActionMapping(unittest.TestCase):
    def test_gripper_convention(self):
        # Meta-World grab effort +1 closes, -1 opens; videovla gripper 1 = open, 0 = closed.
        self.assertEqual(C.mw_to_vla([0, 0, 0, -1.0])[6], 1.0)
        self.assertEqual(C.mw_to_vla([0, 0, 0, 1.0])[6], 0.0)
        self.assertAlmostEqual(float(C.mw_to_vla([0, 0, 0, 0.6])[6]), 0.2, places=6)
        self.assertEqual(C.vla_to_mw([0, 0, 0, 0, 0, 0, 1.0])[3], -1.0)
        self.assertEqual(C.vla_to_mw([0, 0, 0, 0, 0, 0, 0.0])[3], 1.0)

    def test_layout_and_round_trip(self):
        rng = np.random.default_rng(0)
        for _ in range(100):
            a4 = rng.uniform(-1, 1, 4).astype(np.float32)
            a7 = C.mw_to_vla(a4)
            self.assertEqual(a7.shape, (7,))
            self.assertEqual(a7.dtype, np.float32)
            np.testing.assert_array_equal(a7[3:6], 0.0)  # rotation dims unused
            np.testing.assert_allclose(a7[:3], a4[:3])
            np.testing.assert_allclose(C.vla_to_mw(a7), a4, atol=1e-6)

    def test_clipping(self):
        # The experts' P-controllers exceed [-1, 1]; the stored action is what the env executes.
        np.testing.assert_array_equal(C.mw_to_vla([3.0, -2.0, 0.5, 2.0])[[0, 1, 2, 6]], [1.0, -1.0, 0.5, 0.0])
        # A policy's out-of-range gripper or motion is clipped on the way back.
        np.testing.assert_array_equal(C.vla_to_mw([2, -2, 0, 9, 9, 9, -0.5]), [1, -1, 0, 1])
        with self.assertRaises(ValueError):
            C.vla_to_mw([0, 0, 0, 0])


class Tasks(unittest.TestCase):
    def test_instructions(self):
        self.assertGreaterEqual(len(C.TASKS), 3)
        for task, (policy, phrasings) in C.TASKS.items():
            self.assertTrue(task.endswith("-v3"), task)
            self.assertTrue(policy.startswith("Sawyer") and policy.endswith("V3Policy"), policy)
            self.assertGreaterEqual(len(phrasings), 2)
            self.assertEqual(C.instruction(task, 0), phrasings[0])
            self.assertEqual(C.instruction(task, len(phrasings)), phrasings[0])
        self.assertEqual(len({C.DEMO_SEED, C.EVAL_SEED, C.DEV_SEED}), 3)
        self.assertLessEqual(C.IMAGE_SIZE, 128)

    def test_render_overrides_name_known_tasks_and_valid_colours(self):
        colours = list(C.GOAL_MARKER_RGBA.items()) + [
            (task, rgba) for task, geoms in C.GEOM_RGBA.items() for rgba in geoms.values()]
        for task in [*C.GOAL_MARKER_RADIUS, *C.UNTEXTURED_GEOMS, *C.GEOM_RGBA, *C.GOAL_MARKER_RGBA]:
            self.assertIn(task, C.TASKS)
        for task, rgba in colours:
            self.assertEqual(len(rgba), 4, task)
            self.assertTrue(all(0.0 <= c <= 1.0 for c in rgba), (task, rgba))
            # Not the Sawyer arm's red: red may not dominate both other channels.
            self.assertFalse(rgba[0] > 2 * max(rgba[1], rgba[2]), (task, rgba))
        settings = C.render_settings()
        self.assertEqual(settings["goal_marker_rgba"], C.GOAL_MARKER_RGBA)
        self.assertEqual(settings["geom_rgba"], C.GEOM_RGBA)

    def test_drop_shadows_lie_on_the_table_below_what_casts_them(self):
        for task, entries in C.DROP_SHADOWS.items():
            self.assertIn(task, C.TASKS)
            for what, radius, rgba in entries:
                self.assertTrue(0.0 < radius <= 0.06, (task, what, radius))
                self.assertEqual(len(rgba), 4)
                self.assertTrue(all(0.0 <= c <= 1.0 for c in rgba), (task, rgba))

        class Body:
            xpos = np.array([0.05, 0.7, 0.02])

        class Env:
            tcp_center = np.array([0.1, 0.6, 0.25])
            _target_pos = np.array([-0.1, 0.85, 0.3])
            data = type("Data", (), {"body": staticmethod(lambda name: Body)})

        env = Env()
        self.assertEqual(C.shadow_discs(env), [], "no discs unless make_env asked for them")
        env.videovla_drop_shadows = C.DROP_SHADOWS["reach-v3"] + C.DROP_SHADOWS["push-v3"]
        discs = C.shadow_discs(env)
        below = [env.tcp_center, env._target_pos, env.tcp_center, Body.xpos]
        self.assertEqual(len(discs), len(below))
        for d, (what, radius, rgba), p in zip(discs, env.videovla_drop_shadows, below):
            np.testing.assert_allclose(d["pos"][:2], p[:2])
            self.assertTrue(C.TABLE_TOP_Z < d["pos"][2] < C.TABLE_TOP_Z + 0.002, "on the table top")
            np.testing.assert_allclose(d["size"], [radius, radius, 0.0005])
            np.testing.assert_allclose(d["rgba"], rgba)
        self.assertEqual(C.render_settings()["drop_shadows"], {})
        self.assertEqual(C.render_settings(True)["drop_shadows"], C.DROP_SHADOWS)


if __name__ == "__main__":
    unittest.main()
