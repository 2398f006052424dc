"""``dinov2`` matcher: DINOv2 patch features and cosine similarity (paper Sec. 3.1), with sub-patch
refinement and a mutual-nearest-neighbour confidence.

The ViT-S/B/L/G-14 architecture comes from Hugging Face ``transformers`` (``Dinov2Model``, needs
only torch; timm's DINOv2 ViTs need torchvision, which has no CPU build beside ``torch==2.13.0``).
Weights are read from the **official** checkpoint file (``dinov2_vits14_pretrain.pth`` of
facebookresearch/dinov2), whose keys are mapped onto the ``transformers`` layout here, at a
configured path or in the torch hub cache (``$TORCH_HOME/hub/checkpoints``). Nothing is
downloaded. torch is imported only when this backend is chosen.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from p2r_ros.core.match import MatchResult
from p2r_ros.errors import BackendError

PATCH = 14
ARCHS: dict[str, dict[str, Any]] = {
    'vits14': {'hidden_size': 384, 'num_hidden_layers': 12, 'num_attention_heads': 6},
    'vitb14': {'hidden_size': 768, 'num_hidden_layers': 12, 'num_attention_heads': 12},
    'vitl14': {'hidden_size': 1024, 'num_hidden_layers': 24, 'num_attention_heads': 16},
    'vitg14': {'hidden_size': 1536, 'num_hidden_layers': 40, 'num_attention_heads': 24, 'use_swiglu_ffn': True},
}
MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


def checkpoint_name(arch: str) -> str:
    return f'dinov2_{arch}_pretrain.pth'


def fetch_hint(arch: str, where: Path) -> str:
    url = f'https://dl.fbaipublicfiles.com/dinov2/dinov2_{arch}/{checkpoint_name(arch)}'
    return (f'on a machine with internet, download {url} and copy it to {where} '
            '(or set the dinov2_checkpoint parameter to its path)')


def hub_checkpoint(arch: str) -> Path:
    import torch

    return Path(torch.hub.get_dir()) / 'checkpoints' / checkpoint_name(arch)


def official_to_transformers(state: dict[str, Any]) -> dict[str, Any]:
    """Map an official DINOv2 state dict onto ``transformers.Dinov2Model`` names (qkv split in three)."""
    out: dict[str, Any] = {}
    simple = {'cls_token': 'embeddings.cls_token', 'pos_embed': 'embeddings.position_embeddings',
              'patch_embed.proj.weight': 'embeddings.patch_embeddings.projection.weight',
              'patch_embed.proj.bias': 'embeddings.patch_embeddings.projection.bias',
              'norm.weight': 'layernorm.weight', 'norm.bias': 'layernorm.bias'}
    block = {'norm1': 'norm1', 'norm2': 'norm2', 'attn.proj': 'attention.o_proj', 'mlp.fc1': 'mlp.fc1',
             'mlp.fc2': 'mlp.fc2', 'mlp.w12': 'mlp.weights_in', 'mlp.w3': 'mlp.weights_out'}
    for key, value in state.items():
        if key in simple:
            out[simple[key]] = value
            continue
        if key == 'mask_token':
            out['embeddings.mask_token'] = value.reshape(1, -1)
            continue
        m = re.fullmatch(r'blocks\.(\d+)\.(.+)', key)
        if not m:
            out[key] = value  # left for load_state_dict to report as unexpected
            continue
        i, rest = m.groups()
        prefix = f'encoder.layer.{i}.'
        if rest.startswith('attn.qkv.'):
            kind = rest.rsplit('.', 1)[1]
            q, k, v = value.chunk(3, dim=0)
            for name, part in (('q_proj', q), ('k_proj', k), ('v_proj', v)):
                out[f'{prefix}attention.{name}.{kind}'] = part
        elif rest in ('ls1.gamma', 'ls2.gamma'):
            out[f'{prefix}layer_scale{rest[2]}.lambda1'] = value
        else:
            head, kind = rest.rsplit('.', 1)
            out[f'{prefix}{block.get(head, head)}.{kind}'] = value
    return out


def build_model(arch: str) -> Any:
    try:
        from transformers import Dinov2Config, Dinov2Model
    except ImportError as err:
        msg = 'the dinov2 matcher needs torch and transformers: pip install torch==2.13.0 transformers==5.27.1'
        raise BackendError(msg) from err
    if arch not in ARCHS:
        msg = f'unknown DINOv2 architecture {arch!r}; choose one of {", ".join(ARCHS)}'
        raise BackendError(msg)
    config = Dinov2Config(patch_size=PATCH, image_size=518, mlp_ratio=4, layerscale_value=1.0, **ARCHS[arch])
    return Dinov2Model(config)


def load_model(arch: str, checkpoint: str | Path | None) -> Any:
    """The DINOv2 ViT with weights from an official checkpoint (``checkpoint`` or the hub cache)."""
    import torch

    path = Path(checkpoint) if checkpoint else hub_checkpoint(arch)
    if not path.is_file():
        msg = f'DINOv2 checkpoint {path} not found; {fetch_hint(arch, path.parent if checkpoint else path.parent)}'
        raise BackendError(msg)
    try:
        state = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as err:
        msg = f'DINOv2 checkpoint {path} is unreadable ({type(err).__name__}: {err}); {fetch_hint(arch, path.parent)}'
        raise BackendError(msg) from err
    if isinstance(state, dict) and 'model' in state and isinstance(state['model'], dict):
        state = state['model']
    if not isinstance(state, dict):
        msg = f'DINOv2 checkpoint {path} holds no state dict'
        raise BackendError(msg)
    if any(k.startswith('register_tokens') for k in state):
        msg = f'{path} is a register-token DINOv2 (…_reg4); use the plain {checkpoint_name(arch)}'
        raise BackendError(msg)
    model = build_model(arch)
    mapped = official_to_transformers(state)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(mapped))
    unexpected = sorted(set(mapped) - set(expected))
    wrong = sorted(k for k in set(expected) & set(mapped)
                   if k != 'embeddings.position_embeddings' and tuple(expected[k].shape) != tuple(mapped[k].shape))
    if missing or unexpected or wrong:
        msg = (f'DINOv2 checkpoint {path} does not fit dinov2_arch {arch}: '
               f'{len(missing)} missing keys {missing[:3]}, {len(unexpected)} unexpected keys {unexpected[:3]}, '
               f'{len(wrong)} keys of the wrong shape {wrong[:3]}; check dinov2_arch and the file')
        raise BackendError(msg)
    pos = mapped['embeddings.position_embeddings']
    if tuple(pos.shape) != tuple(expected['embeddings.position_embeddings'].shape):
        msg = f'DINOv2 checkpoint {path}: position embeddings {tuple(pos.shape)} do not fit {arch}'
        raise BackendError(msg)
    model.load_state_dict(mapped, strict=True)
    return model.eval()


def model_input_size(h: int, w: int, short_side: int) -> tuple[int, int]:
    """``(H', W')`` multiples of the patch size, the short side near ``short_side``, aspect kept."""
    s = short_side / min(h, w)
    return max(PATCH, int(round(h * s / PATCH)) * PATCH), max(PATCH, int(round(w * s / PATCH)) * PATCH)


def patch_centers(h: int, w: int, hr: int, wr: int) -> np.ndarray:
    """``(hr/14, wr/14, 2)`` original-image pixel ``(u, v)`` of each patch centre.

    Pixel centres sit at integer coordinates; the image is resized from ``h x w`` to ``hr x wr``.
    Patch ``(i, j)`` covers resized pixels ``[14 j, 14 j + 14)``, centred at ``14 j + 6.5``.
    """
    sx, sy = wr / w, hr / h
    j = np.arange(wr // PATCH)
    i = np.arange(hr // PATCH)
    u = (PATCH * j + PATCH / 2) / sx - 0.5
    v = (PATCH * i + PATCH / 2) / sy - 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def point_to_patch(points: np.ndarray, h: int, w: int, hr: int, wr: int) -> np.ndarray:
    """``(n, 2)`` int ``(i, j)`` of the patch that holds each pixel ``(u, v)``."""
    sx, sy = wr / w, hr / h
    j = np.floor((points[:, 0] + 0.5) * sx / PATCH).astype(int)
    i = np.floor((points[:, 1] + 0.5) * sy / PATCH).astype(int)
    return np.stack([np.clip(i, 0, hr // PATCH - 1), np.clip(j, 0, wr // PATCH - 1)], axis=1)


def soft_argmax(sim: np.ndarray, i: int, j: int, *, radius: int = 1, temperature: float = 0.02) -> tuple[float, float]:
    """Sub-patch peak of a similarity map ``(gh, gw)`` around its argmax ``(i, j)``: softmax-weighted mean
    of the patch indices in a ``(2r+1)^2`` window. Returns fractional ``(i, j)``."""
    gh, gw = sim.shape
    fi, fj = soft_argmax_rows(sim.reshape(1, -1), np.array([i * gw + j]), gh, gw, radius=radius,
                              temperature=temperature)
    return float(fi[0]), float(fj[0])
def soft_argmax_rows(sim: np.ndarray, best: np.ndarray, gh: int, gw: int, *, radius: int = 1,
                     temperature: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """:func:`soft_argmax` for many maps at once: row ``k`` of ``sim (n, gh * gw)`` is
    a flattened ``(gh, gw)`` map whose peak is cell ``best[k]``. Returns fractional ``(i, j)`` arrays ``(n,)``;
    cells of the window outside the map weigh nothing."""
    i, j = np.divmod(best.astype(np.int64), gw)
    off = np.arange(-radius, radius + 1)
    ii = (i[:, None, None] + off[None, :, None]) + np.zeros_like(off)[None, None, :]
    jj = (j[:, None, None] + off[None, None, :]) + np.zeros_like(off)[None, :, None]
    ii, jj = ii.reshape(len(best), -1), jj.reshape(len(best), -1)
    inside = (ii >= 0) & (ii < gh) & (jj >= 0) & (jj < gw)
    cells = np.clip(ii, 0, gh - 1) * gw + np.clip(jj, 0, gw - 1)
    win = np.take_along_axis(sim, cells, axis=1).astype(np.float64)
    win = np.where(inside, win, -np.inf)
    wts = np.exp((win - win.max(axis=1, keepdims=True)) / temperature)
    wts /= wts.sum(axis=1, keepdims=True)
    return (wts * ii).sum(axis=1), (wts * jj).sum(axis=1)


def patch_to_pixel(ij: np.ndarray, h: int, w: int, hr: int, wr: int) -> np.ndarray:
    """Fractional patch ``(i, j)`` to original pixel ``(u, v)`` (inverse of :func:`patch_centers`)."""
    sx, sy = wr / w, hr / h
    u = (PATCH * ij[..., 1] + PATCH / 2) / sx - 0.5
    v = (PATCH * ij[..., 0] + PATCH / 2) / sy - 0.5
    return np.stack([u, v], axis=-1)


class DinoV2Matcher:
    """Each demo point goes to the rollout patch of highest cosine similarity, refined below a patch."""

    name = 'dinov2'

    def __init__(self, model: Any, *, device: str, short_side: int = 224, radius: int = 1,
                 temperature: float = 0.02) -> None:
        import torch

        self.torch = torch
        if device == 'auto':
            device = 'cuda' if torch.cuda.is_available() else 'cpu'
        self.device = torch.device(device)
        self.model = model.to(self.device)
        self.short_side = short_side
        self.radius = radius
        self.temperature = temperature

    @classmethod
    def from_config(cls, config: Any) -> DinoV2Matcher:
        model = load_model(config.dinov2_arch, config.dinov2_checkpoint or None)
        return cls(model, device=config.device)

    def features(self, rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        """``(gh, gw, C)`` L2-normalised patch features and the model input size ``(H', W')``."""
        import cv2

        torch = self.torch
        h, w = rgb.shape[:2]
        hr, wr = model_input_size(h, w, self.short_side)
        img = cv2.resize(rgb, (wr, hr), interpolation=cv2.INTER_CUBIC).astype(np.float32) / 255.0
        x = torch.from_numpy(((img - MEAN) / STD).transpose(2, 0, 1)[None]).to(self.device)
        with torch.inference_mode():
            out = self.model(pixel_values=x).last_hidden_state[0, 1:]
        feats = torch.nn.functional.normalize(out.float(), dim=-1).cpu().numpy()
        return feats.reshape(hr // PATCH, wr // PATCH, -1), (hr, wr)

    def match(self, demo_rgb, demo_points, rollout_rgb, *, demo_mask=None, rollout_mask=None):
        pts = np.asarray(demo_points, np.float32).reshape(-1, 2)
        fd, (hd, wd) = self.features(demo_rgb)
        fr, (hr, wr) = self.features(rollout_rgb)
        gh, gw, c = fr.shape
        src = point_to_patch(pts, demo_rgb.shape[0], demo_rgb.shape[1], hd, wd)
        q = fd[src[:, 0], src[:, 1]]  # (n, C)
        sim = q @ fr.reshape(-1, c).T  # (n, gh*gw)
        best = sim.argmax(axis=1)
        back = (fr.reshape(-1, c)[best] @ fd.reshape(-1, c).T).argmax(axis=1)  # rollout patch -> demo patch
        mutual = back == src[:, 0] * fd.shape[1] + src[:, 1]
        h, w = rollout_rgb.shape[:2]
        fi, fj = soft_argmax_rows(sim, best, gh, gw, radius=self.radius, temperature=self.temperature)
        out = patch_to_pixel(np.stack([fi, fj], axis=1), h, w, hr, wr)
        conf = np.clip(sim[np.arange(len(pts)), best], 0, 1) * np.where(mutual, 1.0, 0.3)
        return MatchResult(out.astype(np.float32), conf.astype(np.float32))
