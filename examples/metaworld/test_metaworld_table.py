"""Unit tests of the comparison table's statistics (pure python: no MuJoCo, no server)."""

import pathlib
import sys
import unittest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import metaworld_table as T  # noqa: E402


class Statistics(unittest.TestCase):
    def test_wilson_matches_the_published_interval(self):
        # statsmodels.stats.proportion.proportion_confint(8, 10, method="wilson") = (0.4902, 0.9433).
        lo, hi = T.wilson(8, 10)
        self.assertAlmostEqual(lo, 0.4902, places=3)
        self.assertAlmostEqual(hi, 0.9433, places=3)
        self.assertEqual(T.wilson(0, 0), (0.0, 1.0))
        lo, hi = T.wilson(0, 25)
        self.assertEqual(lo, 0.0)
        self.assertAlmostEqual(hi, 0.1332, places=3)

    def test_auroc_counts_ordered_pairs_and_ties(self):
        self.assertEqual(T.auroc([0.9, 0.8, 0.1, 0.2], [True, True, False, False]), 1.0)
        self.assertEqual(T.auroc([0.1, 0.2, 0.9, 0.8], [True, True, False, False]), 0.0)
        # One success above one failure, tied with the other: (1 + 0.5) / 2.
        self.assertEqual(T.auroc([0.5, 0.5, 0.2], [True, False, False]), 0.75)
        self.assertIsNone(T.auroc([0.3, 0.4], [True, True]))


if __name__ == "__main__":
    unittest.main()
