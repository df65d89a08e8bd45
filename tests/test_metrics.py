import numpy as np
import pytest

from ctrnetx.eval.metrics import (
    add_error,
    auc_add,
    mask_iou,
    pck,
    pose_errors,
    summarize_add,
)


def test_add_of_pure_translation():
    pts = np.random.default_rng(0).normal(size=(7, 3))
    T = np.eye(4)
    T2 = np.eye(4)
    T2[:3, 3] = [0.003, 0.004, 0.0]
    assert add_error(T2, T, pts) == pytest.approx(0.005)
    assert add_error(None, T, pts) == float("inf")


def test_auc_hand_computed():
    # ADD of 0 everywhere -> fraction 1 for every t > 0 -> AUC = 1 - step/2/0.1 (first point is 0)
    assert auc_add([0.0, 0.0]) == pytest.approx(1.0 - 0.5e-5 / 0.1, abs=1e-9)
    # one frame at 0.05 m: fraction is 0 until 0.05 then 1 -> AUC ~ 0.5
    assert auc_add([0.05]) == pytest.approx(0.5, abs=1e-4)
    # a failure halves the DREAM AUC but not the CtRNet variant
    assert auc_add([0.05, np.inf]) == pytest.approx(0.25, abs=1e-4)
    assert auc_add([0.05, np.inf], count_failures=False) == pytest.approx(0.5, abs=1e-4)
    # beyond the max threshold contributes nothing
    assert auc_add([0.2]) == 0.0


def test_pose_errors_and_pck_and_iou():
    T = np.eye(4)
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    T2 = np.eye(4)
    T2[:3, :3] = R
    T2[:3, 3] = [0, 0, 0.01]
    e = pose_errors(T2, T)
    assert e["rotation_deg"] == pytest.approx(90.0)
    assert e["translation_m"] == pytest.approx(0.01)
    assert pck([1.0, 3.0, 6.0], 5.0) == pytest.approx(2 / 3)
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    a[:2] = True
    b[1:3] = True
    assert mask_iou(a, b) == pytest.approx(4 / 12)
    s = summarize_add([0.01, 0.03, np.inf])
    assert s["success_rate"] == pytest.approx(2 / 3) and s["mean_add_m"] == pytest.approx(0.02)


def test_gallery_has_distinct_best_and_worst():
    from ctrnetx.pipeline.evaluate import gallery_picks

    picks = gallery_picks(list(range(10)), 3)
    assert [t for t, _ in picks] == ["best"] * 3 + ["worst"] * 3
    assert [s for _, s in picks] == [0, 1, 2, 9, 8, 7]
    two = gallery_picks([0, 1], 3)
    assert two == [("best", 0), ("worst", 1)]
    assert gallery_picks([5], 3) == [("best", 5)]
