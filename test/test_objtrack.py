"""Rigid objects tracked as wholes in the depth (p2r_ros.core.objtrack), on a synthetic textureless door."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import door_episode, door_frame, door_pixels

from p2r_ros.config import scorer_config
from p2r_ros.core.objtrack import ObjectTracker, object_tracker
from p2r_ros.core.track import make_tracker, track_sequence


def _door_points(step: int = 6):
    """Grid points on the closed door, and their door coordinates."""
    _, coords = door_frame(0.0)
    v, u = np.mgrid[3:coords.shape[0]:step, 3:coords.shape[1]:step]
    c = coords[v, u]
    on = np.isfinite(c).all(axis=-1)
    return np.stack([u[on], v[on]], axis=1).astype(np.float32), c[on]


def _tracker():
    cfg = scorer_config()
    return cfg, make_tracker(cfg)


def test_the_door_scene_agrees_with_its_own_geometry():
    """The scene's true tracks are the renderer's: a point's door coordinates, opened by theta, project to a
    pixel where the renderer shows that same door point."""
    pts, coords = _door_points()
    assert len(pts) >= 20
    for theta in (0.0, 0.3, 0.6):
        frame, at = door_frame(theta)
        uv = door_pixels(theta, coords)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= 127) & (uv[:, 1] >= 0) & (uv[:, 1] <= 95)
        got = at[np.rint(uv[inside, 1]).astype(int), np.rint(uv[inside, 0]).astype(int)]
        ok = np.isfinite(got).all(axis=1)
        assert ok.mean() > 0.9
        # Within the half pixel that rounding moves a point (about 4 mm on the door at 0.9 m).
        assert np.abs(got[ok] - coords[inside][ok]).max() < 0.01
    np.testing.assert_allclose(door_pixels(0.0, coords), pts, atol=0.6)


def test_the_door_is_followed_through_the_bar_and_its_turn():
    """Lucas-Kanade loses the untextured door; the object tracker follows it within a pixel, and reports its
    points hidden while the bar covers them, found again after."""
    frames, thetas = door_episode(0.6)
    pts, coords = _door_points()
    true = np.stack([door_pixels(float(th), coords) for th in thetas])
    cfg, lk = _tracker()
    lk_tracks, _ = track_sequence(lk, frames, pts)
    tracker = ObjectTracker(make_tracker(cfg), np.zeros(len(pts), int), radius_px=6, min_depth=0.1, max_depth=4.0)
    tracks, visible = track_sequence(tracker, frames, pts)
    err = np.linalg.norm(tracks - true, axis=2)
    lk_err = np.linalg.norm(lk_tracks - true, axis=2)
    assert np.median(err[-1]) < 1.0 and np.percentile(err[-1], 90) < 2.0, np.median(err[-1])
    assert np.median(lk_err[-1]) > 3.0, np.median(lk_err[-1])  # what it fixes: the point tracker's drift
    # Covered: the bar (12 px from bar_x) over the true position, while it passes (frames 2-12).
    covered = np.zeros_like(visible)
    for t in range(2, 13):
        bar_x = 20 + 8.0 * (t - 2)
        covered[t] = (true[t, :, 0] >= bar_x + 1) & (true[t, :, 0] <= bar_x + 10)
    assert covered.sum() > 20
    assert (~visible[covered]).mean() > 0.9
    assert visible[-1].mean() > 0.9
    assert np.isfinite(tracker.points_3d).all()


def test_without_depth_the_objects_hold_and_without_groups_the_tracker_is_unchanged():
    frames, _ = door_episode(0.6, n=12)
    pts, _ = _door_points()
    cfg, _ = _tracker()

    def objects():
        return ObjectTracker(make_tracker(cfg), np.zeros(len(pts), int), radius_px=6, min_depth=0.1, max_depth=4.0)

    # Depth lost mid-episode: the door holds where it was last fitted, its points hidden.
    lost = frames[:6] + [type(f)(rgb=f.rgb, stamp_ns=f.stamp_ns) for f in frames[6:]]
    tracks, visible = track_sequence(objects(), lost, pts)
    np.testing.assert_array_equal(tracks[-1], tracks[5])
    assert not visible[6:].any()
    # No depth from the start: the points are the inner tracker's alone.
    no_depth = [type(f)(rgb=f.rgb, stamp_ns=f.stamp_ns) for f in frames]
    tracks, visible = track_sequence(objects(), no_depth, pts)
    lk_tracks, lk_visible = track_sequence(make_tracker(cfg), no_depth, pts)
    np.testing.assert_array_equal(tracks, lk_tracks)
    np.testing.assert_array_equal(visible, lk_visible)
    icp = scorer_config(object_tracker='icp')
    inner = make_tracker(icp)
    assert object_tracker(inner, np.full(len(pts), -1), 128, icp, use_agent_mask=False) is inner
    assert object_tracker(inner, None, 128, icp, use_agent_mask=False) is inner
    assert object_tracker(inner, np.zeros(len(pts), int), 128, scorer_config(object_tracker='none'),
                          use_agent_mask=False) is inner
    assert isinstance(object_tracker(inner, np.zeros(len(pts), int), 128, icp, use_agent_mask=False), ObjectTracker)


@pytest.fixture(scope='module')
def door_returns():
    """The returns of rollouts that open the synthetic door all the way, most of the way, half way and not at all,
    against a demo (with its agent masks, as a simulated demo has them) that opens it all the way, with and
    without the object tracker; the icp demo's checks on the way."""
    from synthetic import door_frame

    from p2r_ros.core import EpisodeScorer, prepare_demo

    demo_frames, thetas = door_episode(0.6, mask=True)
    rollouts = [door_episode(th)[0] for th in (0.6, 0.45, 0.3, 0.0)]
    returns = {}
    for name in ('none', 'icp'):
        cfg = scorer_config(grid_size=16, object_tracker=name)
        demo = prepare_demo(demo_frames, cfg)
        scorer = EpisodeScorer(demo, cfg)
        returns[name] = [scorer.score(r).episode_return for r in rollouts]
        if name == 'icp':
            assert demo.metadata['counts']['object_tracked'] == demo.num_points >= 10
            _, coords = door_frame(0.0)
            at = coords[np.rint(demo.tracks_2d[0, :, 1]).astype(int), np.rint(demo.tracks_2d[0, :, 0]).astype(int)]
            on = np.isfinite(at).all(axis=1)
            assert on.mean() >= 0.9  # the selection's points lie on the door
            goal = door_pixels(float(thetas[-1]), at[on])
            assert np.median(np.linalg.norm(demo.tracks_2d[-1, on] - goal, axis=1)) < 1.5
    return returns


@pytest.mark.slow
def test_the_reward_ranks_how_far_the_door_opened(door_returns):
    """With the object tracker the demo's goal lies where the door's points end, and the returns rank the
    rollouts opened all the way, most of the way, half way and not at all in that order; with Lucas-Kanade alone
    the door's points never move, and every rollout scores the same. (In the fully opened rollout the door turns
    edge-on and the point tracker's points slide onto the wall: the fit no longer starts from their step there.)"""
    full, most, half, closed = door_returns['icp']
    assert full > most > half > closed, door_returns
    none = door_returns['none']
    assert np.ptp(none) < 0.01 * abs(np.mean(none)), door_returns


class _Inner:
    """Lucas-Kanade, with its points reported hidden after ``blind_after`` steps."""

    name = 'lk-spy'
    latency_frames = 0

    def __init__(self, blind_after: int = 10**9):
        self.lk, self.blind_after, self.steps = make_tracker(scorer_config()), blind_after, 0

    def start(self, frame, points):
        self.lk.start(frame, points)

    def step(self, frame):
        s = self.lk.step(frame)
        self.steps += 1
        return s if self.steps <= self.blind_after else type(s)(s.points, np.zeros_like(s.visible))


def test_a_point_is_hidden_where_its_object_is_no_longer_seen():
    """The door goes, the camera sees the wall 0.2 m behind it, and the point tracker loses its points: the fit
    finds nothing within its tolerance and holds the door, and the held points are hidden, although nothing
    nearer covers them."""
    from synthetic import DOOR_WALL_Z

    frames, _ = door_episode(0.0, n=8, bar=False)
    pts, _ = _door_points()
    gone = [type(f)(rgb=f.rgb, depth=np.full_like(f.depth, DOOR_WALL_Z), K=f.K, stamp_ns=f.stamp_ns)
            for f in frames[4:]]
    tracker = ObjectTracker(_Inner(blind_after=3), np.zeros(len(pts), int), radius_px=6, min_depth=0.1,
                            max_depth=4.0)
    tracks, visible = track_sequence(tracker, frames[:4] + gone, pts)
    assert visible[1:4].all()
    np.testing.assert_allclose(tracks[-1], tracks[3], atol=1e-4)
    assert not visible[4:].any()


def test_the_model_stays_near_the_hull_of_its_points_where_the_margin_asks():
    """object_model_margin keeps an object's model within that many grid steps of its points' convex hull (the
    cabinet around a drawer's front is left out); at or above the radius it adds nothing."""
    from p2r_ros.core.objtrack import hull_around

    tri = np.array([[10.0, 10.0], [30.0, 10.0], [10.0, 30.0]])
    inside = hull_around(tri, (40, 40), 0)
    assert inside[12, 12] and inside[10, 20] and not inside[28, 28] and not inside[5, 5]
    wider = hull_around(tri, (40, 40), 4)
    assert wider[6, 20] and not wider[4, 20] and (wider >= inside).all()
    assert not hull_around(np.full((2, 2), np.nan), (40, 40), 3).any()
    pts, _ = _door_points()
    groups = np.zeros(len(pts), int)
    cfg = scorer_config(object_tracker='icp', grid_size=16, object_model_radius=1.0)
    assert object_tracker(make_tracker(cfg), groups, 128, cfg, use_agent_mask=False).hull_margin is None
    cfg = scorer_config(object_tracker='icp', grid_size=16, object_model_radius=1.0, object_model_margin=0.5)
    assert object_tracker(make_tracker(cfg), groups, 128, cfg, use_agent_mask=False).hull_margin == 4


def test_the_point_trackers_step_is_not_tried_where_its_points_left_the_object():
    """The fit's third start is the pose moved by the median step of the point tracker's points; where those
    points slid off the object onto the wall 0.2 m behind it (a textureless face that the tracker cannot hold),
    that start is not tried (it would fit the object's face to the wall's plane)."""
    frames, _ = door_episode(0.0, n=2, bar=False)
    pts, _ = _door_points()
    tracker = ObjectTracker(_Inner(blind_after=10), np.zeros(len(pts), int), radius_px=6, min_depth=0.1,
                            max_depth=4.0)
    tracker.start(frames[0], pts)
    obj = tracker._objects[0]
    visible = np.ones(len(pts), bool)
    R, t = tracker._inner_motion(obj, frames[1], pts + [1.0, 0.0], visible)
    assert 0 < np.linalg.norm(t) < 0.05  # a pixel's slide on the door: tried
    off = np.column_stack([np.full(len(pts), 120.0), pts[:, 1]])  # the wall beside the door
    assert tracker._inner_motion(obj, frames[1], off, visible) is None


def _bundled_oracle_seeds(task: str):
    """A bundled task's demo (frames, truth) and the oracle's seeds: the 32 x 32 grid's points on its moved bodies,
    their bodies and their true tracks."""
    from conftest import BAGS

    from p2r_ros.bench.points import _load

    frames, truth = _load(BAGS / task / 'demo_00')
    h, w = frames[0].size
    step = w / 32
    v, u = np.mgrid[step / 2:h:step, step / 2:w:step]
    grid = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float32)
    body = truth.body_at(grid)
    on = np.isin(body, truth.moved_bodies)
    return frames, truth, grid[on], body[on], truth.tracks(grid[on])


def test_on_the_bundled_door_the_model_takes_in_what_comes_into_view_and_follows_the_swing():
    """The bundled door's demo, its true door points (the seed grid's points on the moved body) tracked with the
    model near them (object_model_margin 0.25). Its first-frame face turns away as the door swings 85 degrees: the
    model as built falls behind and ends more than 4 px off; with object_model_growth it takes in the door's
    surface that comes into view, none of what stays put, and ends within 2.5 px."""
    from p2r_ros.bench.points import oracle_tracker
    from p2r_ros.core.demo import _demo_tracker
    from p2r_ros.core.geometry import project_points

    frames, truth, seeds, bodies, true = _bundled_oracle_seeds('door-open-v3')
    assert len(seeds) >= 10
    w = frames[0].size[1]
    last = {}
    for grow in (False, True):
        cfg = scorer_config(object_tracker='icp', object_model_margin=0.25, object_model_growth=grow)
        tracker = oracle_tracker(_demo_tracker(cfg), bodies, w, cfg, masks=True)
        first = {}
        start = tracker.start

        def started(frame, points, _start=start, _tracker=tracker, _first=first):
            _start(frame, points)
            _first.update({g: len(X) for g, X in _tracker.models.items()})
        tracker.start = started
        tracks, _ = track_sequence(tracker, frames, seeds)
        last[grow] = float(np.median(np.linalg.norm(tracks[-1] - true.tracks[-1], axis=1)))
        (g, model), = tracker.models.items()
        grown = model[first[g]:]
        assert grow == (len(grown) > 0)
    assert last[False] > 4.0 and last[True] < 2.5, last
    # What it took in, where the last frame shows it, lies on the door (in its first frame's camera frame,
    # moved by the fit).
    obj = tracker._objects[g]
    X = grown @ obj.R.T + obj.t
    uv = np.rint(project_points(X, frames[-1].K)).astype(int)
    seen = np.abs(frames[-1].depth[uv[:, 1], uv[:, 0]] - X[:, 2]) < 0.02
    assert seen.sum() >= 10
    on_door = np.isin(truth.segmentation[-1].astype(int)[uv[:, 1], uv[:, 0]] - 1, truth.moved_bodies)
    assert on_door[seen].mean() > 0.95


def test_on_the_bundled_drawer_a_small_model_is_widened_and_follows_the_pull():
    """The bundled drawer's demo (128 px), its true drawer points (the seed grid's six on the moved body) tracked
    with the model near them (object_model_margin 0.25): a model of about 60 points, the handle and little else,
    which the gripper then covers, and the fit falls behind the pull (more than 5 px off at the end). With
    object_model_widen it is widened to 100 points or more and ends within 2 px."""
    from p2r_ros.bench.points import oracle_tracker
    from p2r_ros.core.demo import _demo_tracker
    from p2r_ros.core.objtrack import MIN_MODEL_POINTS

    frames, truth, seeds, bodies, true = _bundled_oracle_seeds('drawer-open-v3')
    assert len(seeds) >= 4
    w = frames[0].size[1]
    last, size = {}, {}
    for widen in (False, True):
        cfg = scorer_config(object_tracker='icp', object_model_margin=0.25, object_model_widen=widen)
        tracker = oracle_tracker(_demo_tracker(cfg), bodies, w, cfg, masks=True)
        tracks, _ = track_sequence(tracker, frames, seeds)
        last[widen] = float(np.median(np.linalg.norm(tracks[-1] - true.tracks[-1], axis=1)))
        (size[widen],) = [len(X) for X in tracker.models.values()]
    assert size[False] < MIN_MODEL_POINTS <= size[True], size
    assert last[False] > 5.0 and last[True] < 2.0, last


def test_an_object_the_fit_holds_still_is_told_from_one_it_follows():
    """Two objects that the selection's motions move 10 cm: the object tracker follows the first (8 cm) and holds
    the second within 1 cm of its start, so only the second's points are held still. The departure selection's
    groups, whose motion only the depth saw, are held still where the fit moves them less than a bound in pixels
    (min_motion_px): a handle that the fit moves 0.1 px is, a door it swings 15 px is not."""
    from p2r_ros.core.demo import _held_still

    H = 20
    ramp = np.linspace(0.0, 1.0, H)[:, None, None]
    start = np.zeros((1, 6, 3)) + [0.0, 0.0, 1.0]
    selected = start + ramp * [0.1, 0.0, 0.0]
    tracked = selected.copy()
    tracked[:, :3] = start[:, :3] + ramp * [0.08, 0.0, 0.0]
    tracked[:, 3:] = start[:, 3:] + ramp * [0.0, 0.01, 0.0]
    tracked[5, 3] = np.nan  # a frame where the fit did not see the point
    group = np.array([0, 0, 0, 1, 1, 1])
    assert _held_still(selected, tracked, group).tolist() == [False] * 3 + [True] * 3
    handle = np.zeros((H, 3, 2)) + ramp * [0.1, 0.0]  # the fit of tier A's first faucet demo, in pixels
    door = np.zeros((H, 3, 2)) + ramp * [15.0, 0.0]
    assert _held_still(None, handle, np.zeros(3, int), least=2.0).all()
    assert not _held_still(None, door, np.zeros(3, int), least=2.0).any()
    assert not _held_still(None, handle, np.zeros(3, int)).any()  # no bound: nothing is held


def test_an_object_the_demos_fit_held_still_is_left_to_the_point_tracker_in_the_rollouts(monkeypatch):
    """Where the object tracker held an object still in the demo, it cannot follow that object from these points
    (tier A's door: the gripper covers them while it pulls); the demo names it, and a rollout's points on it are
    tracked by the point tracker (its rigid filter still holds them to one motion). The synthetic door is followed:
    nothing is held, and the rollout fits it."""
    from p2r_ros.core import EpisodeScorer, demo as demo_module, prepare_demo
    from p2r_ros.core.rigid import RigidFilter

    frames, _ = door_episode(0.6, mask=True)
    rollout = door_episode(0.45)[0]
    cfg = scorer_config(grid_size=16, object_tracker='icp')
    followed = prepare_demo(frames, cfg)
    assert followed.metadata['object_tracker_held_groups'] == []
    scorer = EpisodeScorer(followed, cfg)
    scorer.start(rollout[0])
    assert isinstance(scorer._tracker, ObjectTracker)
    scorer.abort()

    monkeypatch.setattr(demo_module, '_held_still', lambda selected, tracked, group: np.ones(len(group), bool))
    held = prepare_demo(frames, cfg)
    groups = sorted(set(held.groups[held.groups >= 0].tolist()))
    assert held.metadata['object_tracker_held_groups'] == groups and groups
    assert held.metadata['counts']['object_tracker_held_still'] == held.num_points
    scorer = EpisodeScorer(held, cfg)
    scorer.start(rollout[0])
    assert not isinstance(scorer._tracker, ObjectTracker)
    assert isinstance(scorer._filter, RigidFilter)
    for f in rollout[1:]:
        assert np.isfinite(scorer.step(f))
    assert np.isfinite(scorer.end().episode_return)


@pytest.mark.slow
@pytest.mark.parametrize('objects', ['none', 'icp'])
def test_the_bundled_drawers_object_keeps_its_goal_and_its_successes_rank_first(objects):
    """The bundled drawer's demo, with the default object_tracker and with icp: the rigid selection keeps the drawer
    as one object of 43 points (before a candidate had to agree with a motion where that motion moves it, it kept two
    of 13, and the icp fit held one of them still), and every kept point ends within 2 px of the truth with icp,
    3.5 px with the selection's own motion (the default). Scored with it, the drawer's successful rollouts rank
    above its failed ones, from the demo's camera (corner3) and across to corner2 alike (the default ranked
    corner2's failed rollout_003 first, before)."""
    from conftest import BAGS, bag_summary

    from p2r_ros.bench.points import _load
    from p2r_ros.core import EpisodeScorer, prepare_demo
    from p2r_ros.io.bag import read_frames

    cfg = scorer_config(object_tracker=objects)
    frames, truth = _load(BAGS / 'drawer-open-v3' / 'demo_00')
    demo = prepare_demo(frames, cfg)
    counts = demo.metadata['counts']
    assert counts['kept'] >= 30 and counts['rigid_objects'] - counts['rigid_backward_rejected'] == 1, counts
    assert counts.get('object_tracker_held_still', 0) == 0, counts
    true = truth.tracks(demo.tracks_2d[0])
    assert np.isin(true.body, truth.moved_bodies).all()
    assert np.linalg.norm(demo.tracks_2d[-1] - true.tracks[-1], axis=1).max() < {'none': 3.5, 'icp': 2.0}[objects]
    scorer = EpisodeScorer(demo, cfg)
    rollouts = sorted((BAGS / 'drawer-open-v3').glob('rollout_*')) + sorted(
        (BAGS / 'corner2' / 'drawer-open-v3').glob('rollout_*'))
    returns = {p: scorer.score(read_frames(p)).episode_return for p in rollouts}
    success = {p: bool(bag_summary(p)['success']) for p in rollouts}
    good = [returns[p] for p in rollouts if success[p]]
    bad = [returns[p] for p in rollouts if not success[p]]
    assert len(good) >= 2 and len(bad) >= 2
    assert min(good) > max(bad), {p.parent.parent.name + '/' + p.name: (returns[p], success[p]) for p in rollouts}


def test_the_compiled_fit_is_numpys_and_is_compiled_ahead():
    """Offline scoring's numba fit gives numpy's tracks (to 1e-4 px), and warm_up compiled every type that the
    tracker passes it (a read-only depth view as the node's, an agent mask): none is compiled mid-episode."""
    from dataclasses import replace

    from p2r_ros.core import kernels, kernels_compiled

    frames, _ = door_episode(0.6, n=14)
    pts, _ = _door_points()
    cfg, _ = _tracker()
    views = []
    for f in frames:
        depth = f.depth.copy()
        depth.flags.writeable = False
        views.append(replace(f, depth=depth, agent_mask=np.zeros(f.size, np.uint8)))

    def run(module):
        saved = {name: getattr(kernels, name) for name in ('surface_at', 'icp_fit')}
        try:
            for name in saved:
                setattr(kernels, name, getattr(module, name))
            tracker = ObjectTracker(make_tracker(cfg), np.zeros(len(pts), int), radius_px=6, min_depth=0.1,
                                    max_depth=4.0)
            return track_sequence(tracker, views, pts)
        finally:
            for name, fn in saved.items():
                setattr(kernels, name, fn)

    kernels.use_compiled()
    before = len(kernels_compiled.icp_fit.signatures), len(kernels_compiled.surface_at.signatures)
    (ta, va), (tc, vc) = run(kernels.numpy_kernels), run(kernels_compiled)
    assert (len(kernels_compiled.icp_fit.signatures), len(kernels_compiled.surface_at.signatures)) == before
    np.testing.assert_allclose(ta, tc, atol=1e-4)
    np.testing.assert_array_equal(va, vc)


def test_a_rollout_without_depth_is_tracked_by_the_point_tracker_and_says_so():
    from conftest import BAGS

    from p2r_ros.core import EpisodeScorer
    from p2r_ros.core.types import Frame
    from p2r_ros.io.bag import read_frames
    from p2r_ros.io.demo_source import load_demo

    cfg = scorer_config(object_tracker='icp', point_dims='2d')
    demo = load_demo(BAGS / 'drawer-open-v3' / 'demo_00', cfg)
    assert demo.groups is not None
    rollout = read_frames(BAGS / 'drawer-open-v3' / 'rollout_000')[:5]
    bare = [Frame(rgb=f.rgb, stamp_ns=f.stamp_ns) for f in rollout]
    scorer = EpisodeScorer(demo, cfg)
    started = scorer.start(bare[0])
    assert any('object_tracker is icp but' in w and 'provide depth and camera_info' in w for w in started.warnings)
    assert not isinstance(scorer._tracker, ObjectTracker)
    for f in bare[1:]:
        assert np.isfinite(scorer.step(f))
    scorer.abort()
    assert not any('object_tracker' in w for w in scorer.start(rollout[0]).warnings)
    assert isinstance(scorer._tracker, ObjectTracker)
