"""The one stamp pairer: its rule, and live ('drop') and offline ('keep') choosing the same companions."""

from __future__ import annotations

import numpy as np
import pytest

from p2r_ros.io.sync import StampPairer

MS = 1_000_000


def _pairer(**kw):
    args = dict(depth=True, mask=False, info=False, tolerance_ns=20 * MS, unpaired='drop')
    args.update(kw)
    return StampPairer(**args)


def test_same_stamp_leaves_at_once_whichever_comes_first():
    p = _pairer()
    assert p.add('color', 100 * MS, 'c1') == []
    out = p.add('depth', 100 * MS, 'd1')
    assert [(f.color, f.depth) for f in out] == [('c1', 'd1')]
    out = p.add('depth', 133 * MS, 'd2') + p.add('color', 133 * MS, 'c2')
    assert [(f.color, f.depth) for f in out] == [('c2', 'd2')]


def test_nearest_wins_and_the_choice_waits_until_nothing_nearer_can_come():
    p = _pairer()
    p.add('color', 100 * MS, 'c')
    assert p.add('depth', 88 * MS, 'd88') == []  # 12 ms before: a nearer one may follow
    assert p.add('depth', 95 * MS, 'd95') == []  # 5 ms before
    out = p.add('depth', 105 * MS, 'd105')  # 5 ms after: as near, and nothing nearer can come now
    assert [f.depth for f in out] == ['d95']  # of two equally near, the first


def test_none_within_tolerance_is_known_from_a_later_stamp():
    p = _pairer()
    p.add('color', 100 * MS, 'c')
    assert p.add('depth', 125 * MS, 'late') == []
    assert p.dropped['unpaired_depth'] == 1 and p.waiting == 0
    keep = _pairer(unpaired='keep')
    keep.add('color', 100 * MS, 'c')
    out = keep.add('depth', 125 * MS, 'late')
    assert [(f.color, f.depth, f.missing) for f in out] == [('c', None, ('depth',))]


def test_timeout_in_receipt_time_takes_what_is_there():
    p = _pairer(timeout_ns=500 * MS)
    p.add('color', 100 * MS, 'c1', now_ns=0)
    p.add('depth', 95 * MS, 'd', now_ns=0)  # within tolerance, but a nearer one could still come
    p.add('color', 200 * MS, 'c2', now_ns=10 * MS)  # its depth never comes
    assert p.poll(400 * MS) == []
    out = p.poll(600 * MS)
    assert [(f.color, f.depth) for f in out] == [('c1', 'd')]
    assert p.dropped['unpaired_depth'] == 1  # c2: nothing within the tolerance when it gave up


def test_frames_leave_in_colour_order_and_need_camera_info_with_depth():
    p = _pairer(info=True)
    p.add('color', 100 * MS, 'c1')
    p.add('depth', 100 * MS, 'd1')
    p.add('color', 133 * MS, 'c2')
    assert p.add('depth', 133 * MS, 'd2') == []  # both paired, both wait for intrinsics
    out = p.add('info', 0, 'K')
    assert [(f.color, f.depth, f.info) for f in out] == [('c1', 'd1', 'K'), ('c2', 'd2', 'K')]
    flush = _pairer(info=True, unpaired='keep')
    flush.add('color', 100 * MS, 'c')
    flush.add('depth', 100 * MS, 'd')
    assert [(f.depth, f.info, f.missing) for f in flush.flush()] == [('d', None, ('camera_info',))]


def test_backlog_is_bounded():
    p = _pairer(backlog=3)
    for i in range(5):
        p.add('color', i * 33 * MS, f'c{i}')
    assert p.waiting == 3 and p.dropped['pairing_backlog'] == 2


def test_mask_and_depth_are_chosen_each_by_the_rule():
    p = _pairer(mask=True)
    p.add('color', 100 * MS, 'c')
    assert p.add('depth', 100 * MS, 'd') == []  # the mask is still open
    out = p.add('mask', 101 * MS, 'm')
    assert [(f.depth, f.mask) for f in out] == [('d', 'm')]


@pytest.mark.parametrize('seed', range(5))
def test_live_and_offline_choose_the_same_companions(seed):
    """Jittered stamps, lost and shuffled-in messages: every frame both policies emit has the same
    companions, and what 'keep' lets go without a companion is what 'drop' drops."""
    rng = np.random.default_rng(seed)
    events = []
    for i in range(200):
        t = i * 33 * MS
        events.append((t + int(rng.integers(0, 3 * MS)), 'color', t))
        if rng.random() > 0.1:
            events.append((t + int(rng.integers(0, 8 * MS)), 'depth', t + int(rng.integers(-15, 15)) * MS))
        if rng.random() > 0.1:
            events.append((t + int(rng.integers(0, 8 * MS)), 'mask', t + int(rng.integers(-15, 15)) * MS))
    events.sort()
    out = {}
    for policy in ('drop', 'keep'):
        p = _pairer(mask=True, unpaired=policy, history=64, backlog=None)
        got = []
        for arrival, role, stamp in events:
            got += [(f.stamp_ns, f.depth, f.mask) for f in p.add(role, stamp, (role, stamp), now_ns=arrival)]
        got += [(f.stamp_ns, f.depth, f.mask) for f in p.flush()]
        out[policy] = (got, p.dropped)
    kept, _ = out['keep']
    dropped_live, counts = out['drop']
    complete = [g for g in kept if g[1] is not None and g[2] is not None]
    assert dropped_live == complete
    assert sum(counts.values()) == len(kept) - len(complete) > 0


def test_a_stream_that_starts_again_pairs_again():
    """A bag played twice: stamps go back, and the second play pairs as the first did."""
    for companion_first in (False, True):
        p = _pairer(info=True)
        p.add('info', 0, 'K')
        got = []
        for play in range(2):
            for i in range(5):
                t = 1000 * MS + i * 33 * MS
                order = [('depth', f'd{play}{i}'), ('color', f'c{play}{i}')]
                for role, payload in (order if companion_first else order[::-1]):
                    got += [(f.color, f.depth) for f in p.add(role, t, payload)]
        assert got == [(f'c{k}{i}', f'd{k}{i}') for k in range(2) for i in range(5)], companion_first
        assert not p.dropped
