"""The protocols of docs/evaluation.md on hand-made cases whose answers are worked out in the comments."""

import numpy as np
import pytest

from findernet.errors import ConfigError
from findernet.eval.metrics import Exclusion, evaluate_pairs, evaluate_top1, sweep


def on_line(*xs):
    return np.array([[x, 0.0, 0.0] for x in xs])


def test_p1_hand_case():
    # Queries 0-3, database 4-6. Query 0 is 1 m from 4, query 1 is 1 m from 5: two revisit queries.
    positions = on_line(0, 100, 200, 300, 1, 101, 500)
    allowed = np.zeros((7, 7), bool)
    allowed[:4, 4:] = True
    best = np.array([4, 5, 6, 4, -1, -1, -1])  # 0 right, 1 right, 2 wrong (no revisit), 3 wrong
    dist = np.array([0.1, 0.2, 0.15, 0.4, np.inf, np.inf, np.inf])
    result = evaluate_top1(best, dist, positions, allowed)
    # sorted: 0.1 TP (P 1, R 1/2), 0.15 FP (P 1/2, R 1/2), 0.2 TP (P 2/3, R 1), 0.4 FP (P 1/2, R 1)
    np.testing.assert_allclose(result.p1.precision, [1, 0.5, 2 / 3, 0.5])
    np.testing.assert_allclose(result.p1.recall, [0.5, 0.5, 1, 1])
    assert result.p1.average_precision == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    assert result.p1.max_f1 == pytest.approx(0.8)  # at 0.2: 2 (2/3) 1 / (5/3)
    assert result.recall_at_1 == 1.0
    assert (result.n_queries, result.n_revisits) == (7, 2)


def test_p1_wrong_top1_on_a_revisit_query_costs_recall():
    # Query 0 has a revisit (4) but picks 6: an FP and, at every threshold, a missed revisit.
    positions = on_line(0, 100, 200, 300, 1, 101, 500)
    allowed = np.zeros((7, 7), bool)
    allowed[:4, 4:] = True
    best = np.array([6, 5, 6, 6, -1, -1, -1])
    dist = np.array([0.1, 0.2, 0.3, 0.4, np.inf, np.inf, np.inf])
    result = evaluate_top1(best, dist, positions, allowed)
    # 0.1 FP (P 0, R 0), 0.2 TP (P 1/2, R 1/2), 0.3 FP (P 1/3), 0.4 FP (P 1/4)
    np.testing.assert_allclose(result.p1.recall, [0, 0.5, 0.5, 0.5])
    assert result.p1.average_precision == pytest.approx(0.25)
    assert result.p1.max_f1 == pytest.approx(0.5)  # 2 (1/2)(1/2) / 1
    assert result.recall_at_1 == 0.5


def test_logg3d_variant_ignores_the_3_to_20_m_band():
    # Queries 0, 1, 2; database 3 (2 m from q0), 4 (10 m from q1), 5 (2.5 m from q1), 6 (30 m from q2).
    positions = on_line(0, 100, 200, 2, 110, 102.5, 230)
    allowed = np.zeros((7, 7), bool)
    allowed[:3, 3:] = True
    best = np.array([3, 4, 6, -1, -1, -1, -1])
    dist = np.array([0.1, 0.2, 0.3] + [np.inf] * 4)
    result = evaluate_top1(best, dist, positions, allowed)
    # LoGG3D: 0.1 TP, q1 missed -> FN (P 1, R 1/2); 0.2 q1 matched at 10 m: neither -> P 1, R 1;
    # 0.3 q2 at 30 m: FP -> P 1/2, R 1.  Max F1 = 1.
    np.testing.assert_allclose(result.logg3d.precision, [1, 1, 0.5])
    np.testing.assert_allclose(result.logg3d.recall, [0.5, 1, 1])
    assert result.logg3d.max_f1 == pytest.approx(1.0)
    # P1 of the same: 0.1 TP, 0.2 FP (10 m), 0.3 FP; revisit queries 0 and 1 -> AP 1/2, max F1 2/3.
    assert result.p1.average_precision == pytest.approx(0.5)
    assert result.p1.max_f1 == pytest.approx(2 / 3)
    assert result.recall_at_1 == 0.5


def test_p2_hand_case_uses_each_allowed_pair_once():
    positions = on_line(0, 50, 1, 51)
    allowed = Exclusion(frames=1).allowed(np.arange(4))  # pairs (2,0), (3,0), (3,1)
    distances = np.full((4, 4), 99.0)
    distances[2, 0], distances[3, 0], distances[3, 1] = 0.1, 0.2, 0.3  # labels: +, -, +
    curve = evaluate_pairs(distances, positions, allowed)
    np.testing.assert_allclose(curve.precision, [1, 0.5, 2 / 3])
    np.testing.assert_allclose(curve.recall, [0.5, 0.5, 1])
    assert curve.average_precision == pytest.approx(5 / 6)
    assert curve.max_f1 == pytest.approx(0.8)


def test_ties_are_one_threshold_and_inf_is_never_detected():
    curve = sweep([0.1, 0.1, np.inf], [True, False, True], [False, True, False], [False] * 3, [True, False, True])
    np.testing.assert_allclose(curve.thresholds, [0.1])
    np.testing.assert_allclose(curve.precision, [0.5])
    np.testing.assert_allclose(curve.recall, [0.5])
    assert curve.average_precision == pytest.approx(0.25)


def test_no_revisit_gives_nan_not_a_number_that_looks_real():
    positions = on_line(0, 100, 200)
    allowed = ~np.eye(3, dtype=bool)
    result = evaluate_top1(np.array([1, 2, 0]), np.array([0.1, 0.2, 0.3]), positions, allowed)
    assert result.n_revisits == 0
    assert np.isnan(result.p1.average_precision) and np.isnan(result.recall_at_1)


def test_exclusion_windows():
    ids = np.array([0, 10, 60, 61])
    allowed = Exclusion(frames=50).allowed(ids)
    assert allowed[2, 0] and allowed[0, 2] and not allowed[2, 1] and not allowed[3, 2]
    past = Exclusion(frames=50, past_only=True).allowed(ids)
    assert past[2, 0] and not past[0, 2]
    times = np.array([0.0, 29.0, 31.0, 100.0])
    by_time = Exclusion(seconds=30).allowed(ids, times)
    assert by_time[2, 0] and not by_time[1, 0] and by_time[3, 2]
    with pytest.raises(ConfigError, match="timestamps"):
        Exclusion(seconds=30).allowed(ids, None)
    with pytest.raises(ConfigError):
        Exclusion(frames=-1)
