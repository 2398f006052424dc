"""The core on synthetic scenes with known motion (no ROS)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from synthetic import H, OBJECT, W, episode, render

from p2r_ros.config import scorer_config
from p2r_ros.core import EpisodeScorer, prepare_demo
from p2r_ros.core.align import fit_similarity3d, fit_translation2d, umeyama
from p2r_ros.core.demo import grid_points
from p2r_ros.core.reward import REWARD_CLASSES, episode_return, make_reward
from p2r_ros.core.track import make_tracker, track_sequence

START, END = (30.0, 40.0), (80.0, 50.0)
# The synthetic object is 28 px wide; the paper's 20 x 20 grid suits it (the default, 32, is tuned
# for 128 px Meta-World frames; see docs/benchmarks.md).
GRID = 20
SIZE = OBJECT.shape[0]


def _inside(points: np.ndarray, origin: tuple[float, float], margin: float) -> np.ndarray:
    x, y = points[:, 0] - origin[0], points[:, 1] - origin[1]
    return (x >= margin) & (x < SIZE - margin) & (y >= margin) & (y < SIZE - margin)


@pytest.fixture(scope='module')
def demo_frames():
    return episode(START, END, n=20)


def test_tracked_points_stay_within_one_pixel(demo_frames):
    frames, truth = demo_frames
    cfg = scorer_config()
    seeds = grid_points(H, W, 20)
    tracks, _ = track_sequence(make_tracker(cfg), frames, seeds)
    # Object points away from the object's border by half an LK window move rigidly with it.
    interior = _inside(seeds, START, cfg.lk_window_px // 2 + 1)
    assert interior.sum() >= 6
    expected = seeds[interior][None] + (truth - truth[0])[:, None, :]
    err = np.linalg.norm(tracks[:, interior] - expected, axis=2)
    assert err.max() < 1.0


def test_demo_keeps_object_points_and_drops_agent_and_stationary(demo_frames):
    frames, truth = demo_frames
    demo = prepare_demo(frames, scorer_config(grid_size=GRID, point_dims='auto'))
    counts = demo.metadata['counts']
    # The rigid selection counts the background it left as static, the motion selection as stationary.
    assert counts['dropped_agent'] > 0 and counts.get('rigid_static', counts.get('dropped_stationary', 0)) > 0
    first = demo.tracks_2d[0]
    on_object = _inside(first, START, -1.0)
    assert on_object.mean() >= 0.8, f'{(~on_object).sum()} of {len(first)} kept points are off the object'
    assert on_object.sum() >= 10
    # No kept point starts on the agent.
    mask0 = frames[0].agent_mask
    u, v = np.rint(first[:, 0]).astype(int), np.rint(first[:, 1]).astype(int)
    assert not mask0[v, u].any()
    assert demo.has_3d and demo.tracks_3d.shape == (20, demo.num_points, 3)


def test_similarity3d_recovers_rotation_scale_translation():
    rng = np.random.default_rng(3)
    src = rng.uniform(-0.3, 0.3, (60, 3)) + [0, 0, 1.0]
    angle = np.deg2rad(25)
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    axis_mix = np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    R = axis_mix @ R
    s, t = 1.3, np.array([0.1, -0.05, 0.2])
    dst = s * src @ R.T + t
    dst[:12] += rng.uniform(-0.5, 0.5, (12, 3))  # 20 % gross outliers
    fit = fit_similarity3d(src, dst, threshold=0.01)
    assert np.allclose(fit.R, R, atol=1e-6)
    assert fit.scale == pytest.approx(s, abs=1e-6)
    assert np.allclose(fit.t, t, atol=1e-6)
    assert not fit.inliers[:12].any() and fit.inliers[12:].all()
    R2, t2, s2 = umeyama(src[12:], dst[12:])
    assert np.allclose(R2, R) and s2 == pytest.approx(s)


def test_translation2d_is_robust_to_outliers():
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 100, (30, 2))
    dst = src + [5.0, -3.0]
    dst[:5] += 40.0
    fit = fit_translation2d(src, dst, threshold=2.0)
    assert np.allclose(fit.t, [5.0, -3.0])
    assert fit.inliers.sum() == 25


@pytest.mark.parametrize('dims', ['3d', '2d'])
def test_reward_rises_as_object_approaches_goal(demo_frames, dims):
    frames, _ = demo_frames
    cfg = scorer_config(point_dims=dims, grid_size=GRID)
    scorer = EpisodeScorer(prepare_demo(frames, cfg), cfg)
    rollout, _ = episode((20.0, 45.0), (70.0, 55.0), n=20)
    record = scorer.score(rollout)
    assert len(record.rewards) == 20
    moving = slice(5, None)  # the object starts moving a quarter into the episode
    assert np.all(np.diff(record.rewards[moving]) > 0), record.rewards
    assert record.rewards[-1] > -0.02 * (1 if dims == '3d' else 100)
    assert record.dims == (3 if dims == '3d' else 2)


@pytest.mark.parametrize('dims', ['3d', '2d'])
def test_goal_beats_halfway_beats_wrong_way(demo_frames, dims):
    frames, _ = demo_frames
    cfg = scorer_config(point_dims=dims, grid_size=GRID)
    scorer = EpisodeScorer(prepare_demo(frames, cfg), cfg)
    full = scorer.score(episode((20.0, 45.0), (70.0, 55.0), n=20)[0]).episode_return
    half = scorer.score(episode((20.0, 45.0), (70.0, 55.0), n=20, stop_fraction=0.5)[0]).episode_return
    wrong = scorer.score(episode((20.0, 45.0), (2.0, 40.0), n=20)[0]).episode_return
    assert full > half > wrong


def test_episode_return_is_mean_of_rewards(demo_frames):
    frames, _ = demo_frames
    cfg = scorer_config(grid_size=GRID)
    scorer = EpisodeScorer(prepare_demo(frames, cfg), cfg)
    rollout, _ = episode((20.0, 45.0), (70.0, 55.0), n=12)
    first = scorer.start(rollout[0])
    rewards = [first.reward] + [scorer.step(f) for f in rollout[1:]]
    record = scorer.end()
    assert np.allclose(record.rewards, rewards)
    assert record.episode_return == pytest.approx(sum(rewards) / len(rewards))
    assert episode_return(np.array(rewards)) == pytest.approx(record.episode_return)


@pytest.mark.parametrize('name', sorted(REWARD_CLASSES))
def test_every_reward_variant_is_incremental_and_prefers_the_goal(demo_frames, name):
    frames, _ = demo_frames
    cfg = scorer_config(reward=name, grid_size=GRID)
    scorer = EpisodeScorer(prepare_demo(frames, cfg), cfg)
    full = scorer.score(episode((20.0, 45.0), (70.0, 55.0), n=20)[0])
    wrong = scorer.score(episode((20.0, 45.0), (2.0, 40.0), n=20)[0])
    assert len(full.rewards) == 20 and np.isfinite(full.rewards).all()
    assert full.episode_return > wrong.episode_return


def test_online_dtw_and_sinkhorn_against_brute_force():
    rng = np.random.default_rng(1)
    demo = rng.normal(size=(6, 4, 2))
    xs = rng.normal(size=(5, 4, 2))
    dtw = make_reward('dtw', demo, epsilon=0.05, max_frames=100)
    c = np.linalg.norm(xs[:, None] - demo[None], axis=3).mean(axis=2)  # (T, H)
    D = np.full((6, 7), np.inf)
    D[0, 0] = 0
    D = np.full((5, 6), np.inf)
    for t in range(5):
        for j in range(6):
            prev = 0.0 if (t == 0 and j == 0) else min(
                D[t - 1, j] if t else np.inf, D[t - 1, j - 1] if t and j else np.inf, D[t, j - 1] if j else np.inf)
            D[t, j] = c[t, j] + prev
    for t in range(5):
        assert dtw.step(xs[t]) == pytest.approx(-c[t, int(np.argmin(D[t]))])
    sk = make_reward('sinkhorn', demo, epsilon=0.05, max_frames=100)
    r = [sk.step(x) for x in xs]
    assert all(v <= 0 for v in r)


def test_memory_is_bounded(demo_frames):
    frames, _ = demo_frames
    cfg = scorer_config(max_episode_frames=10, reward='sinkhorn')
    scorer = EpisodeScorer(prepare_demo(frames, cfg), cfg)
    rollout, _ = episode((20.0, 45.0), (70.0, 55.0), n=25)
    rewards = [scorer.start(rollout[0]).reward] + [scorer.step(f) for f in rollout[1:]]
    assert len(scorer._reward.rows) == 10  # the sinkhorn history is capped
    record = scorer.end()
    assert len(record.rewards) == 10 and record.truncated and record.frames == 25
    assert list(record.rewards) == rewards[-10:]
    assert record.episode_return == pytest.approx(sum(rewards) / 25, rel=1e-12)  # the whole episode, not the last 10
    assert record.limit_note.startswith('the sinkhorn reward of each frame after the first 10 saw only the last 10')


def test_running_sum_is_the_mean_of_every_reward():
    from p2r_ros.core.reward import RunningSum

    rng = np.random.default_rng(0)
    values = np.r_[rng.normal(-0.7, 0.2, 20000), 1e8, -1e8]  # a long episode, and a sum that cancels
    acc = RunningSum()
    for v in values:
        acc.add(float(v))
    assert acc.count == values.size and acc.mean == pytest.approx(math.fsum(values) / values.size, rel=1e-15)
    acc.add(float('nan'))
    assert acc.count == values.size + 1 and acc.mean == pytest.approx(math.fsum(values) / (values.size + 1), rel=1e-15)


def test_depth_holes_do_not_break_3d(demo_frames):
    frames, _ = demo_frames
    cfg = scorer_config(point_dims='3d', grid_size=GRID)
    scorer = EpisodeScorer(prepare_demo(frames, cfg), cfg)
    rollout, _ = episode((20.0, 45.0), (70.0, 55.0), n=20)
    rng = np.random.default_rng(0)
    for f in rollout[1:]:
        holes = rng.random(f.depth.shape) < 0.3
        f.depth[holes] = np.nan
        f.depth[rng.random(f.depth.shape) < 0.1] = 0.0
    rollout[7].depth[:] = np.nan  # one frame without any depth
    record = scorer.score(rollout)
    assert np.isfinite(record.rewards).all()
    assert record.rewards[-1] > record.rewards[0]


def test_frame_without_agent_mask_uses_heuristic(demo_frames):
    frames, _ = episode(START, END, n=20, agent_mask=False)
    demo = prepare_demo(frames, scorer_config(grid_size=GRID))
    assert demo.metadata['counts']['agent_from_masks'] == 0
    on_object = _inside(demo.tracks_2d[0], START, -1.0)
    assert on_object.mean() >= 0.7


def test_render_helper_sanity():
    f = render((10.0, 10.0), None)
    assert f.rgb.shape == (H, W, 3) and f.depth.shape == (H, W)


def test_sift_demo_features_are_cached_by_content(demo_frames):
    from p2r_ros.core.match import SiftMatcher

    SiftMatcher._demo_cache.clear()
    frames, _ = demo_frames
    demo_rgb, rollout_rgb = frames[0].rgb, frames[-1].rgb
    pts = np.array([[40.0, 40.0], [60.0, 50.0]], np.float32)
    first = SiftMatcher(upscale_below_px=256).match(demo_rgb, pts, rollout_rgb)
    again = SiftMatcher(upscale_below_px=256).match(demo_rgb.copy(), pts, rollout_rgb)  # another instance, an equal image
    assert len(SiftMatcher._demo_cache) == 1
    np.testing.assert_array_equal(first.points, again.points)
    np.testing.assert_array_equal(first.confidence, again.confidence)
    other = demo_rgb.copy()
    other[0, 0] ^= 1  # one pixel differs: not served from the cache
    SiftMatcher(upscale_below_px=256).match(other, pts, rollout_rgb)
    assert len(SiftMatcher._demo_cache) == 2


def _arm_over_a_table(frames: int = 36, seed: int = 3):
    """A textured bar (an arm, 0.8 m from the camera) sweeps left at 3 px a frame over a textured table (1.0 m).
    Returns the frames (RGB-D) and the columns the bar covers in each."""
    import cv2

    from p2r_ros.core.types import Frame

    rng = np.random.default_rng(seed)
    table = cv2.resize(rng.uniform(40, 220, (32, 32, 3)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
    bar = cv2.resize(rng.uniform(0, 255, (32, 6, 3)).astype(np.float32), (18, H), interpolation=cv2.INTER_CUBIC)
    K = np.array([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]])
    out, spans = [], []
    for t in range(frames):
        rgb, depth = table.copy(), np.full((H, W), 1.0, np.float32)
        x0 = W - 3 * t
        lo, hi = max(0, x0), max(0, min(W, x0 + 18))
        if hi > lo:
            rgb[:, lo:hi] = bar[:, lo - x0:hi - x0]
            depth[:, lo:hi] = 0.8
        spans.append((x0, x0 + 18))
        out.append(Frame(rgb=np.clip(rgb, 0, 255).astype(np.uint8), stamp_ns=t, depth=depth, K=K))
    return out, spans


def test_depth_occlusion_holds_the_table_points_that_the_arm_passes_over():
    """Lucas-Kanade alone drags table points along with a textured arm; behind the depth gate they are hidden
    while the arm covers them, stay near where they are, and most are seen again once it has passed. (The
    gate cannot see the 1 to 3 px that Lucas-Kanade's coarse pyramid levels pull a point towards the arm's
    edge before it covers the point: the point's own depth is still the table's.)"""
    frames, spans = _arm_over_a_table()
    seeds = grid_points(H, W, 12)
    covered = np.array([(seeds[:, 0] >= a - 1) & (seeds[:, 0] <= b) for a, b in spans])  # (T, n)
    passed = covered.any(axis=0) & ~covered[-6:].any(axis=0)  # the arm went over them and is gone
    assert passed.sum() >= 30
    plain, _ = track_sequence(make_tracker(scorer_config(depth_occlusion=False)), frames, seeds)
    gated, visible = track_sequence(make_tracker(scorer_config(depth_occlusion=True)), frames, seeds)
    drag_plain = np.linalg.norm(plain[-1] - seeds, axis=-1)[passed]
    drag_gated = np.linalg.norm(gated - seeds, axis=-1).max(axis=0)[passed]
    assert np.median(drag_plain) > 20.0, drag_plain  # the failure the gate is for
    assert np.median(drag_gated) <= 3.0 and np.percentile(drag_gated, 90) <= 6.0, drag_gated
    inner = covered & np.roll(covered, 1, axis=0) & np.roll(covered, -1, axis=0)  # not at the arm's edges
    assert (~visible[inner]).mean() >= 0.9
    assert visible[-1, passed].mean() >= 0.6


def test_depth_occlusion_passes_frames_without_depth_through():
    frames, _ = _arm_over_a_table(frames=8)
    seeds = grid_points(H, W, 8)
    no_depth = [type(f)(rgb=f.rgb, stamp_ns=f.stamp_ns) for f in frames]
    a, va = track_sequence(make_tracker(scorer_config(depth_occlusion=False)), no_depth, seeds)
    b, vb = track_sequence(make_tracker(scorer_config(depth_occlusion=True)), no_depth, seeds)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(va, vb)


def test_value_order_correlation_is_spearman_with_time():
    from scipy.stats import spearmanr

    from p2r_ros.core.reward import value_order_correlation

    assert value_order_correlation(np.arange(10.0)) == pytest.approx(1.0)
    assert value_order_correlation(-np.arange(10.0)) == pytest.approx(-1.0)
    r = np.random.default_rng(0).normal(size=40).round(1)  # ties
    assert value_order_correlation(r) == pytest.approx(spearmanr(r, np.arange(40)).statistic)
    r[[3, 7]] = np.nan
    keep = np.isfinite(r)
    assert value_order_correlation(r) == pytest.approx(spearmanr(r[keep], np.flatnonzero(keep)).statistic)
    assert np.isnan(value_order_correlation(np.ones(5))) and np.isnan(value_order_correlation([1.0, 2.0]))


def _object_under_a_passing_arm(frames: int = 36, *, masks: bool = True):
    """The arm of :func:`_arm_over_a_table` (with its mask, or none) sweeps over a textured table, while a textured
    20 px square (0.9 m) slides right from frame 10. Returns the frames and the square's first-frame box."""
    from synthetic import texture

    from p2r_ros.core.types import Frame

    base, _ = _arm_over_a_table(frames)
    square = np.repeat(texture(20, 20, 7)[..., None], 3, axis=2)
    table = base[0].rgb  # the arm enters from the right edge after the first frame
    out = []
    for t, f in enumerate(base):
        rgb, depth = table.copy(), np.full((H, W), 1.0, np.float32)
        x = 20 + int(round(1.5 * max(0, t - 10)))
        rgb[60:80, x:x + 20], depth[60:80, x:x + 20] = square, 0.9
        arm = f.depth < 0.9  # the arm's columns
        rgb[arm], depth[arm] = f.rgb[arm], 0.8
        out.append(Frame(rgb=rgb, stamp_ns=t, depth=depth, K=f.K, agent_mask=arm if masks else None))
    return out, (20.0, 60.0, 40.0, 80.0)


def test_departure_is_seen_where_a_surface_leaves_not_where_an_arm_passes():
    from p2r_ros.core.demo import departed_at_seeds

    frames, (u0, v0, u1, v1) = _object_under_a_passing_arm()
    seeds = grid_points(H, W, 24)
    departed = departed_at_seeds(frames, seeds, scorer_config())
    def inside(grow):
        return (seeds[:, 0] >= u0 - grow) & (seeds[:, 0] < u1 + grow) & (seeds[:, 1] >= v0 - grow) & (seeds[:, 1] < v1 + grow)

    on_square = inside(0.0)
    # The square's trailing part uncovers the table (farther); the table never shows anything farther than
    # itself, though the arm covers all of it once and the square slides over some of it. (A seed within a
    # pixel and a half of the square's edge takes the square's depth: the nearer surface of its 3x3 window.)
    assert departed[on_square].sum() >= 6
    assert not departed[~inside(1.5)].any()
    # A flying pixel (one frame, one pixel, 0.5 m too far) is no departure.
    flying = [type(f)(rgb=f.rgb, stamp_ns=f.stamp_ns, depth=f.depth.copy(), K=f.K) for f in frames]
    u, v = np.rint(seeds[~inside(1.5)][0]).astype(int)
    flying[5].depth[v, u] = 1.5
    assert not departed_at_seeds(flying, seeds, scorer_config())[~inside(1.5)].any()


def test_open_2x2_drops_specks_and_keeps_blocks_where_they_lie():
    """The opening by a 2x2 square drops specks and keeps every 2x2 block where it lies (OpenCV's MORPH_OPEN with
    an even kernel moves it a pixel down and right)."""
    from p2r_ros.core.demo import open_2x2

    region = np.zeros((12, 12), bool)
    region[3:7, 2:5] = True  # a 4x3 block
    region[9, 9] = region[0, 11] = True  # specks
    assert (open_2x2(region) == np.pad(np.ones((4, 3), bool), ((3, 5), (2, 7)))).all()
    assert not open_2x2(np.zeros((5, 5), bool)).any() and open_2x2(np.ones((5, 5), bool)).all()


@pytest.mark.parametrize('masks', [True, False])
def test_departure_selection_keeps_the_object_and_not_the_dragged_table(masks):
    """Where no rigid object is kept, the kept points are those whose surface the depth saw leave: the
    square's, not the table's that the arm passes over, with the demo's agent masks or without them."""
    from p2r_ros.core.demo import select_seeds

    frames, (u0, v0, u1, v1) = _object_under_a_passing_arm(masks=masks)
    sel = select_seeds(frames, scorer_config(point_selection='motion', grid_size=16, departure_check=True))
    kept = sel.seeds[sel.keep]
    on_square = (kept[:, 0] >= u0 - 0.5) & (kept[:, 0] < u1) & (kept[:, 1] >= v0 - 0.5) & (kept[:, 1] < v1)
    assert sel.counts.get('departure_selection') == 1, sel.counts
    assert len(kept) >= 10 and on_square.mean() >= 0.9, (len(kept), on_square.mean(), sel.counts)
    # The square's points are one group, which the rollout's rigid filter keeps to one motion.
    assert sel.counts['departure_groups'] == 1 and (sel.group[sel.keep] == 0).all()
    # Without depth the motion selection is used as it was.
    no_depth = [type(f)(rgb=f.rgb, stamp_ns=f.stamp_ns, agent_mask=f.agent_mask) for f in frames]
    assert 'departure_selection' not in select_seeds(no_depth, scorer_config(point_selection='motion',
                                                                            departure_check=True)).counts
