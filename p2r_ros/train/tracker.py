"""Training the ``ptrack`` tracker (:mod:`p2r_ros.backends.ptrack`) on clips with true tracks.

The clips come from ``p2r-sim trackdata`` (:mod:`p2r_ros.sim.trackdata`). Training is by frame pairs,
not by unrolling the tracker: each sample is a query point in a clip's first frame, a later frame, and a
search centre where the online tracker would look in that frame (the point's previous position, its
last visible one while it is hidden, or a place up to 24 px off, as after an occlusion or a fast move).
The network learns the offset from the centre to the true position (Huber, where the point is visible)
and whether the point is visible (cross-entropy). The second template is the point's feature in the
latest earlier frame where it was visible, as the tracker keeps it.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from p2r_ros.backends.ptrack import DEFAULT_ARCH, STRIDES, _torch, build_net, normalise, save_weights
from p2r_ros.errors import InputError

CROP = 128
#: The search centre's offset from the truth when it is re-sampled (px, at the clip's scale).
REDETECT_PX = 24.0


class ClipSet:
    """Clips held in memory, and the random training samples drawn from them."""

    def __init__(self, paths: Sequence[Path], *, log: Callable[[str], None] = print) -> None:
        from p2r_ros.sim.trackdata import load_clip

        self.clips = []
        kinds: dict[str, int] = {}
        for p in paths:
            try:
                c = load_clip(p, keys=('rgb', 'tracks', 'visible', 'kind'))  # not the depth: memory
            except Exception as err:  # a clip cut short by a killed generator: skip it, say so
                log(f'skipping {p}: {type(err).__name__}: {err}')
                continue
            if c['tracks'].shape[1] == 0 or c['rgb'].shape[0] < 3:
                continue
            self.clips.append(c)
            kinds[str(c.get('kind', 'scene'))] = kinds.get(str(c.get('kind', 'scene')), 0) + 1
        if not self.clips:
            msg = 'no usable training clip; make some with p2r-sim trackdata --out DIR'
            raise InputError(msg)
        self.kinds = kinds

    def __len__(self) -> int:
        return len(self.clips)

    def sample(self, rng: np.random.Generator, batch: int, targets: int, points: int,
               query_template: float = 0.0) -> dict[str, np.ndarray]:
        """A batch: ``images (B, K+1, 3, C, C)``, and per target ``(B, K, P, ...)`` truths, centres and templates.

        ``query_template``: the share of clips whose second template is the query frame's (as the tracker keeps it
        by default), not the latest visible one's."""
        imgs, q0s, gts, viss, centres, tmpl_pos, tmpl_idx, extras = [], [], [], [], [], [], [], []
        tries = 0
        while len(imgs) < batch:
            clip = self.clips[int(rng.integers(len(self.clips)))]
            out = self._one(clip, rng, targets, points, from_query=bool(rng.uniform() < query_template))
            if out is None:
                tries += 1
                if tries > 100 * batch:
                    msg = (f'no clip gives a sample of {targets} later frames with a point visible in its first '
                           'frame; use longer clips (p2r-sim trackdata --frames) or fewer --targets')
                    raise InputError(msg)
                continue
            for lst, v in zip((imgs, q0s, gts, viss, centres, tmpl_pos, tmpl_idx, extras), out):
                lst.append(v)
        return {'images': np.stack(imgs), 'query': np.stack(q0s), 'truth': np.stack(gts), 'visible': np.stack(viss),
                'centre': np.stack(centres), 'template_pos': np.stack(tmpl_pos), 'template_idx': np.stack(tmpl_idx),
                'extra': np.stack(extras)}

    @staticmethod
    def _one(clip: dict[str, np.ndarray], rng: np.random.Generator, K: int, P: int,
             from_query: bool = False) -> tuple | None:
        rgb, tracks, vis = clip['rgb'], clip['tracks'].astype(np.float32), clip['visible'].astype(bool)
        T, H, W = rgb.shape[:3]
        if T < K + 1:
            return None
        # A random crop of CROP x CROP (clips may be larger), and a random horizontal flip.
        y0, x0 = int(rng.integers(0, H - CROP + 1)), int(rng.integers(0, W - CROP + 1))
        rgb = rgb[:, y0:y0 + CROP, x0:x0 + CROP]
        tracks = tracks - np.array([x0, y0], np.float32)
        inside = np.isfinite(tracks).all(-1) & (tracks >= 0).all(-1) & (tracks <= CROP - 1).all(-1)
        vis = vis & inside
        if rng.uniform() < 0.5:
            rgb = rgb[:, :, ::-1]
            tracks = tracks.copy()
            tracks[..., 0] = CROP - 1 - tracks[..., 0]
        ok = np.flatnonzero(vis[0])
        if len(ok) == 0:
            return None
        # Frames: mostly consecutive runs (what an online tracker sees), sometimes spread out.
        if rng.uniform() < 0.6:
            t = int(rng.integers(1, T - K + 1))
            frames = [t]
            for _ in range(K - 1):
                frames.append(min(T - 1, frames[-1] + int(rng.integers(1, 3))))
            frames = sorted(set(frames))
            while len(frames) < K:
                frames = sorted(set(frames) | {int(rng.integers(1, T))})
        else:
            frames = sorted(rng.choice(np.arange(1, T), K, replace=False).tolist())
        # Points: those ever hidden are over-represented (the case that matters).
        ever_hidden = ~vis[:, ok].all(0)
        w = np.where(ever_hidden, 3.0, 1.0)
        idx = ok[rng.choice(len(ok), P, replace=len(ok) < P, p=w / w.sum())]
        tr, vi = tracks[:, idx], vis[:, idx]
        enc = [0] + frames  # encoded frames
        gt = tr[frames]  # (K, P, 2)
        gv = vi[frames]
        centre = np.zeros((K, P, 2), np.float32)
        tpos = np.zeros((K, P, 2), np.float32)
        tidx = np.zeros((K, P), np.int64)
        extra = np.zeros((K, P, 2), np.float32)
        extra[..., 1] = 1.0
        for k, t in enumerate(frames):
            # The latest frame before t in which each point was visible (the tracker's last position) ...
            seen = vi[:t]  # (t, P)
            last = (t - 1 - np.argmax(seen[::-1], axis=0)).astype(int)
            base = tr[last, np.arange(P)]
            extra[k, :, 0] = np.minimum(t - 1 - last, 20) / 20.0
            # ... and among the encoded frames before this one, the latest where it was visible (the template).
            cand = np.array(enc[:k + 1])
            seen_enc = vi[cand]  # (k+1, P)
            j = np.zeros(P, int) if from_query else (len(cand) - 1 - np.argmax(seen_enc[::-1], axis=0)).astype(int)
            tidx[k] = j
            tpos[k] = tr[cand[j], np.arange(P)] + rng.normal(0, 0.3, (P, 2))
            c = base + rng.normal(0, 0.7, (P, 2))
            jump = (rng.uniform(size=P) < 0.2) & gv[k]
            c[jump] = gt[k, jump] + rng.uniform(-REDETECT_PX, REDETECT_PX, (int(jump.sum()), 2))
            near = (rng.uniform(size=P) < 0.25) & gv[k] & ~jump
            c[near] = gt[k, near] + rng.normal(0, 2.0, (int(near.sum()), 2))
            centre[k] = np.clip(c, 0, CROP - 1)
        gt = np.where(np.isfinite(gt), gt, 0.0).astype(np.float32)
        images = rgb[enc].astype(np.float32)
        # Photometric jitter, the same for the whole clip.
        gain = rng.uniform(0.7, 1.3, 3) * rng.uniform(0.8, 1.2)
        images = np.clip(images * gain + rng.uniform(-20, 20) + rng.normal(0, rng.uniform(0, 4), images.shape), 0, 255)
        return (normalise(images.astype(np.uint8)), tr[0].astype(np.float32), gt, gv, centre, tpos, tidx, extra)


def train(clips: ClipSet, *, iters: int, batch: int = 8, targets: int = 5, points: int = 64, lr: float = 2e-3,
          seed: int = 0, threads: int = 0, arch: dict[str, Any] | None = None,
          log: Callable[[str], None] = print, checkpoint: str | Path | None = None,
          checkpoint_every: int = 250, init: str | Path | None = None,
          query_template: float = 0.0) -> tuple[Any, dict[str, Any]]:
    """Train a network on ``clips``; returns it and the training report (losses every 10 iterations).

    ``checkpoint``: a weights file rewritten every ``checkpoint_every`` iterations (to try a run before it ends).
    ``init``: weights to start from (a fine-tune; their architecture is kept). ``query_template``: see
    :meth:`ClipSet.sample`."""
    torch = _torch()
    F = torch.nn.functional
    arch = {**DEFAULT_ARCH, **(arch or {})}
    prev_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    init_info: dict[str, Any] = {}
    if init:
        from p2r_ros.backends.ptrack import load_weights

        net, header = load_weights(init)
        net.train()
        arch = {**DEFAULT_ARCH, **(header.get('arch') or {})}
        init_info = {'init': str(init), 'init_info': header.get('info') or {}}
    else:
        net = build_net(arch)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    warm = max(1, min(100, iters // 10))
    sched = torch.optim.lr_scheduler.LambdaLR(  # a linear warm-up, then a cosine decay to 2% of lr
        opt, lambda i: (i + 1) / warm if i < warm else 0.02 + 0.98 * 0.5 * (1 + np.cos(np.pi * (i - warm) / max(1, iters - warm))))
    report: dict[str, Any] = {'loss': [], 'position_px': [], 'visibility_accuracy': [], 'clips': len(clips),
                              'clip_kinds': clips.kinds}
    t0 = time.time()
    acc_loss, acc_err, acc_vis, acc_n = 0.0, 0.0, 0.0, 0
    try:
        for it in range(iters):
            b = clips.sample(rng, batch, targets, points, query_template=query_template)
            B, E = b['images'].shape[:2]
            K = E - 1
            imgs = torch.from_numpy(b['images']).reshape(B * E, *b['images'].shape[2:])
            feats = net.encode(imgs)
            feats = [f.reshape(B, E, *f.shape[1:]) for f in feats]
            q0 = net.query([f[:, 0] for f in feats], torch.from_numpy(b['query']))  # (B, P, C)
            # Templates: each encoded frame sampled at the template positions, then the right frame picked.
            tpos = torch.from_numpy(b['template_pos'])  # (B, K, P, 2)
            tidx = torch.from_numpy(b['template_idx'])  # (B, K, P)
            qt = []
            for lvl, f in enumerate(feats):
                per = []
                for k in range(K):
                    cand = torch.stack([net.sample(f[:, e], tpos[:, k][:, :, None], STRIDES[lvl])[:, :, 0]
                                        for e in range(k + 1)], 1)  # (B, k+1, P, C)
                    per.append(torch.gather(cand, 1, tidx[:, k][:, None, :, None].expand(-1, 1, -1, cand.shape[-1]))[:, 0])
                qt.append(torch.stack(per, 1).reshape(B * K, -1, f.shape[2]))
            tf = [f[:, 1:].reshape(B * K, *f.shape[2:]) for f in feats]
            q0k = [q[:, None].expand(-1, K, -1, -1).reshape(B * K, -1, q.shape[-1]) for q in q0]
            centre = torch.from_numpy(b['centre']).reshape(B * K, -1, 2)
            extra = torch.from_numpy(b['extra']).reshape(B * K, -1, 2)
            positions, logits = net.refine(tf, q0k, qt, centre, extra, dense=True)
            gt = torch.from_numpy(b['truth']).reshape(B * K, -1, 2)
            vis = torch.from_numpy(b['visible']).reshape(B * K, -1).float()
            n_vis = vis.sum().clamp(min=1)
            loss = 0.0
            for w, p, lg in zip((0.5, 1.0), positions, logits):
                err = F.huber_loss(p, gt, reduction='none', delta=1.0).sum(-1)
                loss = loss + w * (0.25 * (err * vis).sum() / n_vis + F.binary_cross_entropy_with_logits(lg, vis))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            sched.step()
            with torch.no_grad():
                dist = (positions[-1] - gt).norm(dim=-1)
                acc_loss += float(loss)
                acc_err += float((dist * vis).sum() / n_vis)
                acc_vis += float(((logits[-1] > 0).float() == vis).float().mean())
                acc_n += 1
            if (it + 1) % 10 == 0 or it == iters - 1:
                report['loss'].append(round(acc_loss / acc_n, 5))
                report['position_px'].append(round(acc_err / acc_n, 4))
                report['visibility_accuracy'].append(round(acc_vis / acc_n, 4))
                acc_loss, acc_err, acc_vis, acc_n = 0.0, 0.0, 0.0, 0
            if checkpoint is not None and (it + 1) % checkpoint_every == 0:
                save_weights(net, checkpoint, arch=arch, max_side_px=256, info={'iters': it + 1})
            if (it + 1) % 100 == 0 or it == iters - 1:
                log(f'iter {it + 1}/{iters}: loss {report["loss"][-1]:.4f}, visible points {report["position_px"][-1]:.2f} '
                    f'px off, visibility right {report["visibility_accuracy"][-1]:.3f} ({time.time() - t0:.0f} s)')
    finally:
        if threads:
            torch.set_num_threads(prev_threads)
    report.update({'iters': iters, 'seconds': round(time.time() - t0, 1),
                   'settings': {'iters': iters, 'batch': batch, 'targets': targets, 'points': points, 'lr': lr,
                                'seed': seed, 'threads': threads or prev_threads, 'arch': arch,
                                'query_template': query_template, **init_info}})
    return net.eval(), report


def evaluate_clips(trackers: Mapping[str, Callable[[np.ndarray, tuple[int, int]], Any]], paths: Sequence[Path], *,
                   on: str = 'all') -> dict[str, dict[str, float]]:
    """TAP-Vid metrics (means over the clips, and how many) of each tracker on held-out clips, each clip read
    once and queried at its first frame. ``trackers``: ``{name: make(bodies, (h, w))}``, a new tracker given each
    query's true body and the image size.

    ``on``: ``'all'`` the clip's queries; ``'moved'`` those on the bodies the scene moves (not the agent), the
    oracle's points (clips written before they held depth and bodies are skipped). Frames carry the clip's depth
    and intrinsics where it has them."""
    from p2r_ros.bench.metrics import tapvid_metrics
    from p2r_ros.core.track import track_sequence
    from p2r_ros.core.types import Frame
    from p2r_ros.sim.trackdata import load_clip

    if on not in ('all', 'moved'):
        raise ValueError(f"on must be 'all' or 'moved', not {on!r}")
    rows: dict[str, list[dict[str, float]]] = {name: [] for name in trackers}
    for p in paths:
        c = load_clip(p)
        if on == 'moved':
            if 'body' not in c:
                continue
            q = np.isin(c['body'], c['moved_bodies']) & ~np.isin(c['body'], c['agent_bodies'])
        else:
            q = np.ones(c['tracks'].shape[1], bool)
        if not q.any():
            continue
        tracks, visible = c['tracks'][:, q], c['visible'][:, q]
        bodies = c['body'][q] if 'body' in c else np.full(int(q.sum()), -1, np.int32)
        depth = c.get('depth')
        frames = [Frame(rgb=np.ascontiguousarray(im), stamp_ns=i,
                        depth=None if depth is None else depth[i], K=None if depth is None else c['K'])
                  for i, im in enumerate(c['rgb'])]
        for name, make in trackers.items():
            pred, pv = track_sequence(make(bodies, c['rgb'].shape[1:3]), frames, tracks[0])
            rows[name].append(tapvid_metrics(pred, pv, tracks, visible, c['rgb'].shape[1:3]))
    out = {k: {m: float(np.nanmean([r[m] for r in v])) for m in ('delta_avg', 'occlusion_accuracy', 'average_jaccard')}
           for k, v in rows.items() if v}
    for k, v in out.items():
        v['clips'] = len(rows[k])
    return out


def train_from_clips(data: Sequence[str | Path], out: str | Path, *, val: Sequence[str | Path] = (),
                     log: Callable[[str], None] = print, **kwargs: Any) -> dict[str, Any]:
    """Train on every clip under ``data``, write the weights to ``out`` and the report beside it
    (``out + '.json'``); the report holds the validation figures on the clips under ``val``."""
    from p2r_ros.config import scorer_config
    from p2r_ros.sim.trackdata import index_clips

    paths = [p for d in data for p in index_clips(d)]
    if not paths:
        raise InputError(f'no clip (.npz) under {", ".join(map(str, data))}; make some with p2r-sim trackdata')
    clips = ClipSet(paths, log=log)
    log(f'{len(clips)} clips ({", ".join(f"{v} {k}" for k, v in sorted(clips.kinds.items()))})')
    net, report = train(clips, log=log, checkpoint=str(out) + '.partial', **kwargs)
    Path(str(out) + '.partial').unlink(missing_ok=True)
    report['data'] = [str(d) for d in data]
    # The Meta-World tasks the clips came from (their names say it: mw_<seed>_<i>_<task>_<clip>.npz).
    report['tasks'] = sorted({p.stem.split('_')[3] for p in paths if p.stem.startswith('mw_') and p.stem.count('_') >= 4})
    header = {'arch': report['settings']['arch'], 'max_side_px': 256}
    save_weights(net, out, arch=header['arch'], max_side_px=header['max_side_px'],
                 info={**{k: report[k] for k in ('iters', 'seconds', 'clips', 'clip_kinds')},
                       **({'fine_tuned_from': report['settings']['init_info']} if 'init' in report['settings'] else {})})
    val_paths = [p for d in val for p in index_clips(d)]
    if val_paths:
        t = time.time()
        from p2r_ros.backends.ptrack import PtrackTracker
        from p2r_ros.core.track import make_tracker

        lk_config = scorer_config({})
        report['validation'] = evaluate_clips({'ptrack': lambda *_: PtrackTracker(net, header),
                                               'lk': lambda *_: make_tracker(lk_config)}, val_paths)
        report['validation']['clips'] = len(val_paths)
        log(f'validation on {len(val_paths)} clips ({time.time() - t:.0f} s): {json.dumps(report["validation"])}')
    Path(str(out) + '.json').write_text(json.dumps(report, indent=1))
    return report
