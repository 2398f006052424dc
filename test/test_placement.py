"""Each demo object found again in a rollout's first frame (p2r_ros.core.placement), on a synthetic scene: a
textured floor that stays put and a plain box that the rollout puts elsewhere, so that the features around
the box's points (the floor's) carry them by the floor's motion."""

from __future__ import annotations

import numpy as np
import pytest

from p2r_ros.config import scorer_config
from p2r_ros.core.episode import EpisodeScorer
from p2r_ros.core.placement import DemoPlacement, place_objects
from p2r_ros.core.types import DemoTracks, Frame

H, W = 96, 128
K = np.array([[100.0, 0.0, 64.0], [0.0, 100.0, 48.0], [0.0, 0.0, 1.0]])
FLOOR_M, BOX_M = 1.0, 0.85
BOX = (34, 30, 30, 24)  # u, v, width, height of the box's top in the demo (px)


def scene(shift: tuple[int, int] | None) -> Frame:
    """The floor (a checker with noise, at 1 m) and the box's top (plain, two stripes, at 0.85 m) moved by
    ``shift`` px from where the demo has it; ``None``: no box."""
    rng = np.random.default_rng(7)
    v, u = np.mgrid[0:H, 0:W]
    checker = ((u // 8 + v // 8) % 2).astype(np.float64)
    rgb = np.stack([80 + 90 * checker, 90 + 60 * checker, 70 + 40 * checker], axis=-1)
    rgb += rng.normal(0, 12, rgb.shape)
    depth = np.full((H, W), FLOOR_M, np.float32)
    if shift is not None:
        u0, v0, bw, bh = BOX
        u0, v0 = u0 + shift[0], v0 + shift[1]
        top = (u >= u0) & (u < u0 + bw) & (v >= v0) & (v < v0 + bh)
        rgb[top] = (200, 40, 40)
        rgb[top & (u - u0 < 4)] = (120, 20, 20)
        rgb[top & (v - v0 > bh - 5)] = (230, 200, 60)
        depth[top] = BOX_M
    return Frame(np.clip(rgb, 0, 255).astype(np.uint8), depth, K.copy())


def box_points() -> np.ndarray:
    u0, v0, bw, bh = BOX
    v, u = np.mgrid[v0 + 4:v0 + bh - 3:5, u0 + 4:u0 + bw - 3:5]
    return np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float32)


def test_a_plain_object_carried_by_the_floors_features_is_put_back_on_itself():
    demo, rollout = scene((0, 0)), scene((21, 9))
    pts = box_points()
    matched = pts.copy()  # where the floor's features carry them: nowhere
    out, placed = place_objects(demo.rgb, demo.depth, K, pts, np.zeros(len(pts), int), rollout.rgb, rollout.depth,
                                K, matched, radius_px=12, depth_range=(0.1, 4.0))
    assert placed.all()
    np.testing.assert_allclose(out, pts + np.float32([21, 9]), atol=0.5)
    # The template search started ahead (as a start runs it beside the matcher) gives the same placement.
    placement = DemoPlacement(demo.rgb, demo.depth, K, pts, np.zeros(len(pts), int), radius_px=12,
                              depth_range=(0.1, 4.0))
    ahead = placement.place(rollout.rgb, rollout.depth, K, matched, steps=placement.search(rollout.rgb))
    np.testing.assert_array_equal(ahead[0], out)
    np.testing.assert_array_equal(ahead[1], placed)


def test_an_object_that_is_not_there_is_left_where_it_was_matched_and_points_without_an_object_too():
    demo, rollout = scene((0, 0)), scene(None)
    pts = box_points()
    groups = np.zeros(len(pts), int)
    groups[:3] = -1
    matched = pts + np.float32([2, 1])
    out, placed = place_objects(demo.rgb, demo.depth, K, pts, groups, rollout.rgb, rollout.depth, K, matched,
                                radius_px=12, depth_range=(0.1, 4.0))
    assert not placed.any()
    np.testing.assert_array_equal(out, matched)
    out, placed = place_objects(demo.rgb, demo.depth, K, pts, groups, scene((10, 0)).rgb, scene((10, 0)).depth, K,
                                matched, radius_px=12, depth_range=(0.1, 4.0))
    assert placed[3:].all() and not placed[:3].any()
    np.testing.assert_array_equal(out[:3], matched[:3])


def _demo(pts: np.ndarray, frame: Frame) -> DemoTracks:
    end = pts + np.float32([0, -10])  # the box lifted 10 px up the image
    return DemoTracks(tracks_2d=np.stack([pts, end]), visible=np.ones((2, len(pts)), bool), first_rgb=frame.rgb,
                      groups=np.zeros(len(pts), int), K=K.copy(), first_depth=frame.depth)


@pytest.mark.parametrize('placement', [False, True])
def test_the_scorer_starts_on_the_object_with_object_placement(placement):
    """The sift matcher carries the box's points by the floor's features; with ``object_placement`` the
    episode starts with them on the box, as a robot's topics give it (colour, depth and camera_info)."""
    demo_frame, rollout = scene((0, 0)), scene((21, 9))
    pts = box_points()
    scorer = EpisodeScorer(_demo(pts, demo_frame), scorer_config({'object_placement': placement}))
    start = scorer.start(rollout)
    err = np.linalg.norm(start.matched_points - (pts + np.float32([21, 9])), axis=1)
    if placement:
        assert np.median(err) < 0.5, np.median(err)
    else:
        assert np.median(err) > 5.0, np.median(err)  # what it fixes
    scorer.end()


def test_a_rollout_without_valid_depth_or_smaller_than_the_template_keeps_its_matches():
    demo, rollout = scene((0, 0)), scene((21, 9))
    pts = box_points()
    matched = pts + np.float32([1, 1])
    groups = np.zeros(len(pts), int)
    holes = np.full_like(rollout.depth, np.nan)
    out, placed = place_objects(demo.rgb, demo.depth, K, pts, groups, rollout.rgb, holes, K, matched, radius_px=12,
                                depth_range=(0.1, 4.0))
    assert not placed.any() and np.array_equal(out, matched)
    tiny = Frame(rollout.rgb[:16, :16].copy(), rollout.depth[:16, :16].copy(), K.copy())
    out, placed = place_objects(demo.rgb, demo.depth, K, pts, groups, tiny.rgb, tiny.depth, K, matched, radius_px=12,
                                depth_range=(0.1, 4.0))
    assert not placed.any() and np.array_equal(out, matched)
