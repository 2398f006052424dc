"""Rigid motions of point groups (p2r_ros.core.rigid) and the objects a demo moves (p2r_ros.core.objects)."""

from __future__ import annotations

import numpy as np
from synthetic import episode

from p2r_ros.config import scorer_config
from p2r_ros.core.rigid import RigidFilter, kabsch, kabsch_batch, ransac_rigid


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * Kx @ Kx


def test_kabsch_recovers_a_motion_and_batches_agree():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(10, 3))
    R, t = _rotation([1, 2, 3], 0.7), np.array([0.1, -0.2, 0.3])
    Rf, tf = kabsch(P, P @ R.T + t)
    np.testing.assert_allclose(Rf, R, atol=1e-9)
    np.testing.assert_allclose(tf, t, atol=1e-9)
    Rb, tb = kabsch_batch(P[None, :3], (P @ R.T + t)[None, :3])
    np.testing.assert_allclose(Rb[0], R, atol=1e-9)
    np.testing.assert_allclose(tb[0], t, atol=1e-9)


def test_ransac_rigid_ignores_outliers():
    rng = np.random.default_rng(1)
    P = rng.uniform(-0.2, 0.2, size=(40, 3)) + [0, 0, 1.0]
    R, t = _rotation([0, 1, 0], 0.3), np.array([0.05, 0.0, 0.02])
    Q = P @ R.T + t
    Q[:12] += rng.uniform(0.1, 0.3, size=(12, 3))  # dragged off
    Rf, tf, inl = ransac_rigid(P, Q, 0.01)
    assert inl[12:].all() and not inl[:12].any()
    np.testing.assert_allclose(Rf, R, atol=1e-9)


def test_rigid_filter_keeps_each_group_to_its_motion():
    rng = np.random.default_rng(2)
    first = rng.uniform(-0.1, 0.1, size=(30, 3)) + [0.0, 0.0, 1.0]
    groups = np.array([0] * 12 + [1] * 12 + [-1] * 6)
    filt = RigidFilter(first, groups, threshold=0.02)
    for step in range(1, 6):
        R0, t0 = _rotation([0, 0, 1], 0.05 * step), np.array([0.01 * step, 0.0, 0.0])
        t1 = np.array([0.0, -0.02 * step, 0.0])
        truth = first.copy()
        truth[:12] = first[:12] @ R0.T + t0
        truth[12:24] = first[12:24] + t1
        measured = truth.copy()
        measured[[0, 1, 13]] += 0.2          # dragged by the arm
        measured[[5, 20]] = np.nan           # in a depth hole
        valid = np.ones(30, bool)
        valid[2] = False                     # hidden
        out = filt.step(measured, valid)
        np.testing.assert_allclose(out.points[:24], truth[:24], atol=1e-9)
        np.testing.assert_allclose(out.points[24:], measured[24:], atol=1e-12)  # no group: as measured
        assert not out.inliers[[0, 1, 2, 5, 13, 20]].any() and out.inliers[[3, 4, 14]].all()


def test_rigid_filter_in_the_image_follows_an_affine_motion():
    rng = np.random.default_rng(3)
    first = rng.uniform(20, 60, size=(10, 2))
    filt = RigidFilter(first, np.zeros(10, int), threshold=2.0)
    A, t = np.array([[0.98, -0.1], [0.12, 1.02]]), np.array([4.0, -2.0])
    measured = first @ A.T + t
    measured[[1, 7]] += [9.0, 3.0]  # dragged
    out = filt.step(measured, np.ones(10, bool))
    np.testing.assert_allclose(out.points, first @ A.T + t, atol=1e-9)
    assert out.inliers.sum() == 8 and not out.inliers[[1, 7]].any()


def test_rigid_selection_finds_the_moving_object_of_a_synthetic_rgbd_demo():
    from p2r_ros.core.demo import select_seeds

    frames, truth = episode((30.0, 40.0), (80.0, 50.0), n=20)
    cfg = scorer_config(grid_size=20)
    sel = select_seeds(frames, cfg)
    assert sel.group is not None and sel.counts['rigid_objects'] >= 1
    first = sel.seeds[sel.keep]
    x, y = first[:, 0] - truth[0, 0], first[:, 1] - truth[0, 1]
    on_object = (x >= -1) & (x < 29) & (y >= -1) & (y < 29)
    assert sel.keep.sum() >= 10 and on_object.mean() >= 0.9
    # Kept tracks follow the object to its end position.
    moved = sel.tracks[-1, sel.keep] - sel.tracks[0, sel.keep]
    np.testing.assert_allclose(np.median(moved, axis=0), truth[-1] - truth[0], atol=1.0)


def test_the_trajectory_ransac_leaves_still_points_out_of_a_motion_that_moves_late():
    """An object still for 30 frames, then pulled 6 cm in 10 (a drawer under the gripper), beside still points that
    a tracker dragged for two frames each, as the arm passed them: all are candidates. The still points lie where
    the object's motion puts them in 3 frames of 4, but in none of the frames where that motion moves them, so
    they are not its members (they were, when every frame counted alike); the object's points are."""
    from p2r_ros.core.objects import _dominant_motion

    rng = np.random.default_rng(0)
    H = 40
    obj = rng.uniform(-0.03, 0.03, size=(12, 3)) + [0.0, 0.0, 1.0]
    still = rng.uniform(-0.05, 0.05, size=(30, 3)) + [0.0, 0.0, 1.0]
    pull = np.clip((np.arange(H) - 29) / 10.0, 0.0, 1.0)[:, None] * [0.06, 0.0, 0.0]  # (H, 3)
    X = np.concatenate([obj[None] + pull[:, None], np.repeat(still[None], H, axis=0)], axis=1)
    for i in range(12, X.shape[1]):  # each dragged for two frames as the arm passes it, in its own direction
        f = rng.integers(1, H - 2)
        X[f:f + 2, i] += rng.normal(size=3) * 0.02
    X += rng.normal(scale=0.001, size=X.shape)
    ok = np.ones(X.shape[:2], bool)
    members = _dominant_motion(X, ok, np.ones(X.shape[1], bool), np.full(X.shape[1], 0.01), np.random.default_rng(1))
    assert members[:12].all() and not members[12:].any(), np.flatnonzero(members)


def test_an_affine_fit_to_points_along_a_line_stays_finite():
    """Points on a line (a thin drawer front seen edge-on) leave an affine fit free across the line: it is a
    similarity there, and a group's other points stay near their measured motion."""
    from p2r_ros.core.rigid import RigidFilter, fit_affine2d

    P = np.array([[10.0, 20.0], [20.0, 20.1], [30.0, 19.9], [40.0, 20.0]])
    Q = P + [3.0, -1.0] + [[0.0, 0.1], [0.0, -0.1], [0.0, 0.1], [0.0, -0.1]]  # measurement noise across the line
    A, t = fit_affine2d(P, Q)
    np.testing.assert_allclose(P @ A.T + t, Q, atol=0.2)
    assert np.abs(A).max() < 2.0
    first = np.vstack([P, [[25.0, 40.0]]])  # a point of the group off the line
    f = RigidFilter(first, np.zeros(5, int), threshold=3.0)
    out = f.step(np.vstack([Q, [[np.nan, np.nan]]]), np.array([True, True, True, True, False]))  # the plain affine fit: 27 px off
    np.testing.assert_allclose(out.points[4], [28.0, 39.0], atol=1.0)


def test_an_object_trackers_goal_on_no_backward_object_is_lost():
    """The object tracker's goal for an object passes where it lies on an object that the demo played backward finds
    (any of its draws' masks); where it lies on none, that object's points are lost, and keep the selection's motion."""
    from p2r_ros.core.demo import _off_backward_objects

    first = np.zeros((20, 20), bool)
    first[5:10, 5:10] = True
    goal = np.array([[6.0, 6.0], [7.0, 7.0], [15.0, 15.0], [16.0, 16.0], [8.0, 8.0]])
    group = np.array([0, 0, 1, 1, 2])
    assert _off_backward_objects((first,), goal, group).tolist() == [False, False, True, True, False]
    second = np.zeros((20, 20), bool)
    second[14:18, 14:18] = True
    assert not _off_backward_objects((first, second), goal, group).any()
    assert not _off_backward_objects((), goal, group).any()  # no backward check made (no rigid object): nothing to go by


def test_each_draw_of_the_rigid_search_is_its_own_and_repeats():
    """``find_objects``' draw seeds its RANSAC: the same draw gives the same objects, and the synthetic object is
    found whatever the draw."""
    from p2r_ros.core.demo import _find_objects, _object_tracks

    frames, truth = episode((30.0, 40.0), (80.0, 50.0), n=20)
    cfg = scorer_config(grid_size=20)
    tracked = _object_tracks(frames, cfg)
    runs = [_find_objects(frames, tracked, cfg, d)[0] for d in (0, 1, 0)]
    np.testing.assert_array_equal(runs[0].group, runs[2].group)
    for objects in runs:
        first = tracked.seeds[objects.group >= 0]
        x, y = first[:, 0] - truth[0, 0], first[:, 1] - truth[0, 1]
        assert len(first) >= 10 and ((x >= -1) & (x < 29) & (y >= -1) & (y < 29)).mean() >= 0.9
